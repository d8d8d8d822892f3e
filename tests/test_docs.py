"""The README and docs/ say what is true of this tree (issue 46).

- every relative link (and image) of README.md and docs/*.md names a file that exists, and every
  ``#anchor`` a heading of its target (GitHub's slugs);
- every ``python -m zebrajax.X ...`` command in their code blocks parses its arguments and its
  config overrides: the command's ``main(argv)`` runs with the function that would do the work
  replaced by a stop, so argparse, the config file, the ``key=value`` overrides (keys and types)
  and the checks made before any work all run, and nothing is trained, rendered or read;
- every ``python benchmarks/X.py ...`` command parses its arguments (argparse stopped after it);
- the Python examples' imports resolve; ``tests/...py::name``, file paths and ``zebrajax.*``
  names in inline code exist; ``pip install -e '.[extra]'`` names extras of pyproject.toml;
- the README keeps its front-page shape: under 300 lines of at most 100 columns (the docs too),
  and command 2 is the test command ``.ci/run`` runs.
"""

from __future__ import annotations

import argparse
import bisect
import importlib
import importlib.util
import inspect
import pathlib
import re
import shlex
import sys
import tomllib
import unicodedata

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]
MAX_COLUMNS = 100
README_MAX_LINES = 300
TEST_COMMAND = "python -m pytest -q tests"


# ------------------------------------------------------------------------------ markdown


def _blocks(text: str):
    """(kind, language, text) pieces of a markdown file: "code" for fenced blocks, "text" else.
    Indented code (four spaces after a blank line) stays text: it holds no links we check."""
    out, buf, lang, fence = [], [], "", None
    for line in text.splitlines(keepends=True):
        m = re.match(r"^(\s*)(```+|~~~+)\s*([\w+-]*)", line)
        if fence is None and m:
            out.append(("text", "", "".join(buf)))
            buf, fence, lang = [], m.group(2), m.group(3).lower()
        elif fence is not None and line.strip().startswith(fence[:3]) and \
                line.strip().strip(fence[0]) == "":
            out.append(("code", lang, "".join(buf)))
            buf, fence, lang = [], None, ""
        else:
            buf.append(line)
    out.append(("code" if fence else "text", lang, "".join(buf)))
    return out


def _strip_inline_code(text: str) -> str:
    return re.sub(r"`[^`]+`", "", text)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: markdown links reduced to their text, lowercased, every
    character but letters, marks, digits, '_', '-' and ' ' dropped, spaces to '-'."""
    h = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip())
    h = h.lower()
    kept = "".join(c for c in h if c in " -_" or unicodedata.category(c)[0] in "LMN")
    return kept.replace(" ", "-")


def _anchors(path: pathlib.Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for kind, _, text in _blocks(path.read_text(encoding="utf-8")):
        if kind != "text":
            continue
        for line in text.splitlines():
            m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
            if not m:
                continue
            s = _slug(m.group(1))
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out


def _links(path: pathlib.Path):
    """(target, line number) of every inline link, image and reference definition outside code
    (fenced blocks and inline code)."""
    text = path.read_text(encoding="utf-8")
    line_starts = [0] + [i + 1 for i, c in enumerate(text) if c == "\n"]
    pos = 0
    for kind, _, part in _blocks(text):
        start = text.index(part, pos) if part else pos
        pos = start + len(part)
        if kind != "text":
            continue
        body = _strip_inline_code(part)
        targets = [m.group(1) for m in re.finditer(
            r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)", body)]
        targets += re.findall(r"^\s*\[[^\]]+\]:\s*(\S+)", body, re.MULTILINE)
        for target in targets:  # the line of the target's first occurrence in this part
            offset = start + max(part.find(target), 0)
            yield target, bisect.bisect_right(line_starts, offset)


def _commands(path: pathlib.Path):
    """Every shell command of the file's code blocks (shell or unlabelled ones), backslash
    continuations joined, comments dropped, split at ``&&``, ``||``, ``;`` and ``|``: lists of
    words."""
    for kind, lang, text in _blocks(path.read_text(encoding="utf-8")):
        if kind != "code" or lang not in ("", "bash", "sh", "shell", "console"):
            continue
        for line in re.sub(r"\\\n", " ", text).splitlines():
            lex = shlex.shlex(line, posix=True, punctuation_chars=True)
            lex.whitespace_split = True
            lex.commenters = "#"
            try:
                words = list(lex)
            except ValueError as e:  # an unclosed quote
                raise AssertionError(f"{path.name}: cannot split {line!r}: {e}") from None
            cmd: list[str] = []
            for w in words:
                if w in ("&&", "||", ";", "|", "&"):
                    if cmd:
                        yield cmd
                    cmd = []
                else:
                    cmd.append(w)
            if cmd:
                yield cmd


def _python_blocks(path: pathlib.Path):
    for kind, lang, text in _blocks(path.read_text(encoding="utf-8")):
        if kind == "code" and lang in ("python", "py"):
            yield text


def _inline_code(path: pathlib.Path):
    for kind, _, text in _blocks(path.read_text(encoding="utf-8")):
        if kind == "text":
            yield from (c.replace("\n", " ") for c in re.findall(r"`([^`]+)`", text))


def _doc_id(path: pathlib.Path) -> str:
    return str(path.relative_to(ROOT))


# ------------------------------------------------------------------------------ shape


def test_the_readme_is_a_front_page():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) < README_MAX_LINES, f"README.md has {len(lines)} lines"


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_lines_fit_in_100_columns(doc):
    lines = doc.read_text(encoding="utf-8").splitlines()
    long = [(i, len(line)) for i, line in enumerate(lines, 1) if len(line) > MAX_COLUMNS]
    assert not long, f"{_doc_id(doc)}: lines over {MAX_COLUMNS} columns (line, length): {long}"


def test_the_readme_starts_with_the_two_commands_ci_runs():
    code = [(lang, t) for kind, lang, t in _blocks(README.read_text(encoding="utf-8"))
            if kind == "code"]
    commands = [t for lang, t in code if "zebrajax.train experiments/quickstart.py" in t]
    assert commands, "the README's quick start block is missing"
    block = commands[0]
    install, tests = block.split("# 2.", 1)
    assert "pip install -e ." in install and "python -m zebrajax.evaluate" in install
    # command 2 works in a new shell: it activates the venv before pip and pytest
    assert ". .venv/bin/activate" in tests and "pip install -e '.[test]'" in tests
    assert TEST_COMMAND in tests
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert re.search(rf"^{re.escape(TEST_COMMAND)}\s*$", ci, re.MULTILINE), \
        ".ci/run no longer runs the README's test command"
    assert "pip install -q -e '.[test]'" in ci


# ------------------------------------------------------------------------------ links


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_links_resolve(doc):
    bad = []
    for target, line in _links(doc):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (doc.parent / file_part).resolve() if file_part else doc
        if not dest.exists():
            bad.append(f"line {line}: {target} (no such file)")
            continue
        if ROOT not in dest.parents and dest != ROOT:
            bad.append(f"line {line}: {target} (outside the repository)")
            continue
        if anchor:
            if dest.suffix != ".md":
                bad.append(f"line {line}: {target} (an anchor into a non-markdown file)")
            elif anchor not in _anchors(dest):
                bad.append(f"line {line}: {target} (no heading with that anchor in "
                           f"{dest.relative_to(ROOT)})")
    assert not bad, f"{_doc_id(doc)}:\n" + "\n".join(bad)


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_reference_links_are_defined(doc):
    text = "".join(_strip_inline_code(t) for kind, _, t in
                   _blocks(doc.read_text(encoding="utf-8")) if kind == "text")
    defined = {m.lower() for m in re.findall(r"^\s*\[([^\]]+)\]:", text, re.MULTILINE)}
    used = {m.lower() for m in re.findall(r"\]\[([^\]]+)\]", text)}
    assert used <= defined, f"{_doc_id(doc)}: undefined link labels {sorted(used - defined)}"


def test_slugs_follow_githubs_rules():
    assert _slug("Scores equal to the BOP toolkit's; installing the tests without CUDA "
                 "(issue 24)") == ("scores-equal-to-the-bop-toolkits-installing-the-tests-"
                                   "without-cuda-issue-24")
    assert _slug("The `.npz` format (format_version 1)") == "the-npz-format-format_version-1"
    assert _slug("Back to eight (item 5): the budget's spare hour spent on steps") == \
        "back-to-eight-item-5-the-budgets-spare-hour-spent-on-steps"


def test_the_checks_find_what_they_look_for(tmp_path):
    """The extractors on a known text: links outside inline code, the headings' anchors, shell
    commands with continuations joined, split at ``&&`` and comments dropped."""
    (tmp_path / "a.md").write_text("# Top\n\n## Sub part\n\n[ok](#sub-part) [x](b.md#nope)\n"
                                   "`[not](a link)`\n\n```bash\npython -m zebrajax.train "
                                   "cfg.py \\\n    a=1 && python -m zebrajax.evaluate cfg.py "
                                   "--workdir w  # note\n```\n", encoding="utf-8")
    (tmp_path / "b.md").write_text("# B\n", encoding="utf-8")
    doc = tmp_path / "a.md"
    assert [t for t, _ in _links(doc)] == ["#sub-part", "b.md#nope"]
    assert _anchors(doc) == {"top", "sub-part"}
    assert list(_commands(doc)) == [
        ["python", "-m", "zebrajax.train", "cfg.py", "a=1"],
        ["python", "-m", "zebrajax.evaluate", "cfg.py", "--workdir", "w"]]


# ------------------------------------------------------------------------------ commands


class _Stop(Exception):
    """Raised in place of a command's work: everything before it (parsing, config) passed."""


def _stop(*args, **kwargs):
    raise _Stop()


def _stop_loading_sweep(config, workdir, config_arg, overrides, *args, **kwargs):
    """A stand-in for sweep.run: load the sweep's config with the overrides, then stop."""
    from zebrajax import config as config_lib

    module = config_lib.load_module(config)
    assert hasattr(module, "sweep"), f"{config} has no sweep(arg)"
    config_lib.load(config, overrides, config_arg)
    raise _Stop()


def _stop_checking_overrides(path, out, obj_id, codes, overrides):
    from zebrajax import config as config_lib

    config_lib.apply_overrides(config_lib.base(), list(overrides))
    raise _Stop()


def _stub_work(monkeypatch, module_name: str):
    """Replace what ``python -m module_name`` would do after checking its input by a stop."""
    mod = importlib.import_module(module_name)
    if module_name == "zebrajax.train":
        monkeypatch.setattr(mod, "train_and_evaluate", _stop)
    elif module_name == "zebrajax.evaluate":
        monkeypatch.setattr(mod.report, "run", _stop)
    elif module_name == "zebrajax.predict":
        monkeypatch.setattr(mod.photos, "find_images", _stop)
    elif module_name == "zebrajax.convert":
        monkeypatch.setattr(mod, "convert", _stop_checking_overrides)
    elif module_name == "zebrajax.encode":
        monkeypatch.setattr(mod, "find_models", _stop)
        monkeypatch.setattr(mod, "encode_folder", _stop)
    elif module_name == "zebrajax.synthesize":
        monkeypatch.setattr(mod, "synthesize", _stop)
    elif module_name == "zebrajax.render_labels":
        monkeypatch.setattr(mod, "run", _stop)
    elif module_name == "zebrajax.sweep":
        monkeypatch.setattr(mod, "run", _stop_loading_sweep)
    else:
        raise AssertionError(f"{module_name}: tests/test_docs.py does not know what this command "
                             "does after parsing; add it to _stub_work")
    return mod


def _doc_commands():
    """(doc, words) of every zebrajax or benchmark command the docs show."""
    out = []
    for doc in DOCS:
        for words in _commands(doc):
            if words[:1] not in (["python"], ["python3"]) or len(words) < 2:
                continue
            module = words[1] == "-m" and len(words) > 2 and words[2].startswith("zebrajax")
            if module or words[1].startswith("benchmarks/"):
                out.append((doc, words))
    return out


COMMANDS = _doc_commands()


def _command_id(item) -> str:
    doc, words = item
    return f"{_doc_id(doc)}: {' '.join(words)[:90]}"


def test_the_docs_show_commands_of_every_kind():
    modules = {w[2] for _, w in COMMANDS if w[1] == "-m"}
    assert {"zebrajax.train", "zebrajax.evaluate", "zebrajax.predict", "zebrajax.convert",
            "zebrajax.encode", "zebrajax.synthesize", "zebrajax.render_labels",
            "zebrajax.sweep"} <= modules
    assert any(w[1].startswith("benchmarks/") for _, w in COMMANDS)


@pytest.mark.parametrize("item", COMMANDS, ids=_command_id)
def test_command_parses(item, monkeypatch, capsys):
    doc, words = item
    monkeypatch.chdir(ROOT)
    if words[1] == "-m":
        module_name, argv = words[2], words[3:]
        main = _stub_work(monkeypatch, module_name).main
    else:
        script = ROOT / words[1]
        assert script.is_file(), f"{_doc_id(doc)}: {words[1]} does not exist"
        argv = words[2:]
        spec = importlib.util.spec_from_file_location(f"_docs_{script.stem}", script)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        for name in ("parse_args", "parse_intermixed_args"):
            monkeypatch.setattr(argparse.ArgumentParser, name,
                                _parse_then_stop(getattr(argparse.ArgumentParser, name)))
        monkeypatch.setattr(sys, "argv", [str(script), *argv])
        main = mod.main if _takes_argv(mod.main) else (lambda _argv: mod.main())
    try:
        result = main(argv)
    except _Stop:
        return
    except SystemExit as e:
        if e.code == 0 and ("--help" in argv or "-h" in argv):
            return
        err = capsys.readouterr().err
        pytest.fail(f"{_doc_id(doc)}: `{' '.join(words)}` does not parse (exit {e.code}):\n{err}")
    err = capsys.readouterr().err
    pytest.fail(f"{_doc_id(doc)}: `{' '.join(words)}` stopped before its work "
                f"(returned {result}):\n{err}")


def _parse_then_stop(parse):
    def parse_then_stop(self, args=None, namespace=None):
        parse(self, args, namespace)  # argparse's own errors: SystemExit(2)
        raise _Stop()

    return parse_then_stop


def _takes_argv(fn) -> bool:
    return bool(inspect.signature(fn).parameters)


# ------------------------------------------------------------------------------ names


def _pyproject_extras() -> set[str]:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return set(tomllib.load(f)["project"]["optional-dependencies"])


def test_pip_extras_exist():
    extras = _pyproject_extras()
    bad = []
    for doc in DOCS:
        text = doc.read_text(encoding="utf-8")
        for m in re.finditer(r"\.\[([\w,-]+)\]", text):
            missing = set(m.group(1).split(",")) - extras
            if missing:
                bad.append(f"{_doc_id(doc)}: extra(s) {sorted(missing)} not in pyproject.toml")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_python_examples_import(doc):
    bad = []
    for block in _python_blocks(doc):
        for line in block.splitlines():
            m = re.match(r"^\s*from\s+([\w.]+)\s+import\s+(.+)$", line)
            if m:
                mod = importlib.import_module(m.group(1))
                for name in (n.strip().split(" as ")[0] for n in m.group(2).split(",")):
                    if not hasattr(mod, name):
                        try:
                            importlib.import_module(f"{m.group(1)}.{name}")
                        except ImportError:
                            bad.append(line.strip())
                continue
            m = re.match(r"^\s*import\s+([\w.]+)", line)
            if m:
                try:
                    importlib.import_module(m.group(1))
                except ImportError:
                    bad.append(line.strip())
    assert not bad, f"{_doc_id(doc)}: imports that fail: {bad}"


def _test_names(path: pathlib.Path) -> set[str]:
    return set(re.findall(r"^(?:async\s+)?def\s+(test_\w+)", path.read_text(encoding="utf-8"),
                          re.MULTILINE))


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_named_tests_files_and_modules_exist(doc):
    bad = []
    for code in _inline_code(doc):
        code = code.strip()
        m = re.fullmatch(r"(?:tests/)?(test_\w+\.py)(?:::(\w+)(?:\[[^\]]*\])?)?", code)
        if m:
            path = ROOT / "tests" / m.group(1)
            if not path.is_file():
                bad.append(f"{code}: no such test file")
            elif m.group(2) and m.group(2) not in _test_names(path):
                bad.append(f"{code}: no such test in {m.group(1)}")
            continue
        m = re.fullmatch(r"((?:benchmarks|experiments|zebrajax|tests|docs|\.ci)/[\w./-]+)", code)
        if m and not any(c in code for c in "{}*<>") and not (ROOT / code).exists():
            bad.append(f"{code}: no such file or folder")
            continue
        m = re.fullmatch(r"(zebrajax(?:\.\w+)+)", code)
        if m and not _resolves(m.group(1)):
            bad.append(f"{code}: no such module or attribute")
    assert not bad, f"{_doc_id(doc)}:\n" + "\n".join(bad)


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        name = ".".join(parts[:i])
        try:
            obj = importlib.import_module(name)
        except ImportError:
            continue
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_config_overrides_in_the_text_are_config_fields(doc):
    """``key=value`` in inline code, where ``key`` is a config field or section: the key exists
    and the value has the field's type."""
    from zebrajax import config as config_lib

    base = config_lib.base()
    bad = []
    for code in _inline_code(doc):
        m = re.fullmatch(r"([a-z_]+)((?:\.[a-z_]+)*)=(\S+)", code.strip())
        if not m or m.group(1) not in base:
            continue
        value = m.group(3)
        if "|" in value:  # alternatives: DIR|skimage|ufoai
            value = value.split("|")[0]
        if re.fullmatch(r"[A-Z][A-Z_]*", value):  # a placeholder: val_every=N, DIR
            continue
        try:
            config_lib.apply_overrides(config_lib.base(), [f"{m.group(1)}{m.group(2)}={value}"])
        except (KeyError, ValueError) as e:
            bad.append(f"{code}: {e}")
    assert not bad, f"{_doc_id(doc)}:\n" + "\n".join(bad)


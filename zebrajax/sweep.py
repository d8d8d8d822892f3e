"""Checkpointed ablation sweeps: ``python -m zebrajax.sweep CONFIG [--workdir DIR] [k=v ...]``.

    python -m zebrajax.sweep experiments/ablation_radix.py --config-arg cpu   # CPU-sized, minutes
    python -m zebrajax.sweep experiments/ablation_radix.py --workdir runs/radix \\
        --detections detections/lmo_faster_rcnn.json                          # the paper's Table 1
    python -m zebrajax.sweep experiments/ablation_bits.py --solvers ransac_epnp,magsac

A sweep is declared in its config file: next to ``get_config(arg)``, ``sweep(arg)`` yields one
override dict per point (``{"net.radix": 4}``; an optional ``"name"`` entry names the point's
folder) and an optional ``SWEEP_EVAL = {"solvers": (...), "bits_used": (...)}`` names the
evaluations run over every trained point (defaults: the config's solver list below, all bits).

Each point trains in ``{workdir}/{name}/`` with :mod:`zebrajax.train` (its own checkpoints), so
re-running the same command skips finished points, resumes the interrupted one from its newest
checkpoint and evaluates only what has no ``results.json`` yet.  Evaluations never retrain: the
solver comparison and the inference-time bit truncation (the paper's Fig. 4b: ADD(-S) from the
first j bits, via the prefix tables) run over the trained networks.  ``{workdir}/sweep.json``
records the points; a changed sweep in the same workdir is an error naming the difference.

Seeds (``--seeds 0,1,2`` or ``SWEEP_EVAL["seeds"]``): every point is trained and evaluated at
each seed, in ``{workdir}/{name}/seed-{s}/``, with ``seed=s`` (initialisation, batches) and,
where the config synthesizes its data, ``data_seed=s`` with ``dataset_root`` + ``_seed{s}`` (other
scenes per seed; a fixed dataset stays fixed).  The tables then give per point the mean, the
standard deviation and the 95 % t interval over seeds, and every point's paired difference from
the first point over the seeds both have (:mod:`zebrajax.evaluation.stats`); seeds can be added
to a finished sweep, which then trains only the new ones.

Results: ``{workdir}/results.md`` (tables shaped like the paper's: rows = points, columns =
solvers; rows = points, columns = bits used; error rate per bit position), ``results.csv`` (one
row per point x seed x solver x bits used) and the plots ``bits_used.png`` (ADD(-S) vs bits
used, with the seeds' 95 % intervals), ``bit_errors.png`` (error rate per bit position, the
paper's Fig. 4c) and ``points.png`` (ADD(-S) per point and solver at the full code, the seeds'
intervals and every seed as a dot: the paper's Table 1 as a figure).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from zebrajax import storage
from zebrajax import config as config_lib
from zebrajax.evaluation import report, stats, validation
from zebrajax.model import checkpoint
from zebrajax.pose import pnp
from zebrajax.training import loop

DEFAULT_SOLVERS = ("ransac_epnp",)
SWEEP_FILE = "sweep.json"


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (tuple, list)):
        return "-".join(_fmt(x) for x in v)
    return str(v).replace("/", "-").replace(os.sep, "-")


def point_name(overrides: dict) -> str:
    """A folder name for a point: its ``name`` entry, else ``key-value`` pairs of the overrides
    by their last key component (``{"net.radix": 4, "net.bits": 16}`` -> ``radix-4_bits-16``)."""
    if "name" in overrides:
        return str(overrides["name"])
    if not overrides:
        return "base"
    return "_".join(f"{k.split('.')[-1]}-{_fmt(v)}" for k, v in overrides.items())


def load_sweep(path: str, arg: str | None = None, overrides=()) -> list[dict]:
    """The points of a sweep config: [{"name", "overrides", "config"}] in order, each config
    built (and so checked: unknown keys and mistyped values are errors naming the point)."""
    module = config_lib.load_module(path)
    if not hasattr(module, "sweep"):
        raise ValueError(f"{path}: a sweep config must define sweep(arg=None) yielding override "
                         "dicts")
    points, names = [], set()
    for i, ov in enumerate(module.sweep(arg)):
        if not isinstance(ov, dict):
            raise ValueError(f"{path}: sweep() point {i} is a {type(ov).__name__}, not a dict")
        name = point_name(ov)
        if name in names:
            raise ValueError(f"{path}: two sweep points are named {name!r}; add a 'name' entry")
        names.add(name)
        point_ov = {k: v for k, v in ov.items() if k != "name"}
        try:
            cfg = config_lib.load(path, list(overrides), arg)
            config_lib.apply_overrides(cfg, point_ov)
            config_lib.validate(cfg)
        except (KeyError, ValueError) as e:
            raise ValueError(f"{path}: sweep point {i} ({name}): {e}") from None
        points.append({"name": name, "overrides": point_ov, "config": cfg})
    if not points:
        raise ValueError(f"{path}: sweep() yielded no points")
    return points


def eval_spec(path: str) -> dict:
    """``SWEEP_EVAL`` of a sweep config with defaults filled in."""
    spec = dict(getattr(config_lib.load_module(path), "SWEEP_EVAL", {}))
    unknown = set(spec) - {"solvers", "bits_used", "seeds"}
    if unknown:
        raise ValueError(f"{path}: SWEEP_EVAL has unknown keys {sorted(unknown)}")
    return {"solvers": tuple(spec.get("solvers", DEFAULT_SOLVERS)),
            "bits_used": tuple(spec.get("bits_used", ())),
            "seeds": tuple(int(x) for x in spec.get("seeds", ()))}


def seeded(cfg, seed: int):
    """A point's config at one seed: ``seed`` (initialisation, batches) and, where the config
    synthesizes its data, ``data_seed`` with a dataset folder of its own."""
    out = cfg.copy_and_resolve_references()
    out.seed = int(seed)
    syn = out.synthetic
    if syn.images > 0 or syn.test_images > 0 or syn.val_images > 0:
        out.data_seed = int(seed)
        out.dataset_root = f"{cfg.dataset_root.rstrip(os.sep)}_seed{int(seed)}"
    config_lib.validate(out)
    return out


def _check_record(workdir: str, record: dict) -> None:
    """Write sweep.json, or check the existing one declares the same points."""
    path = os.path.join(workdir, SWEEP_FILE)
    if os.path.isfile(path):
        with open(path) as f:
            old = json.load(f)
        old_pts = {p["name"]: p["overrides"] for p in old["points"]}
        new_pts = {p["name"]: p["overrides"] for p in record["points"]}
        changed = [n for n in new_pts if n in old_pts and old_pts[n] != new_pts[n]]
        if (changed or old.get("base_overrides") != record["base_overrides"]
                or bool(old.get("seeds")) != bool(record.get("seeds"))):
            raise ValueError(f"{path}: this workdir holds a different sweep (points {changed or ''}"
                             f" base overrides {old.get('base_overrides')} vs "
                             f"{record['base_overrides']}); use another --workdir")
        record = {**record, "seeds": sorted(set(old.get("seeds") or []) | set(record["seeds"]))}
        if set(new_pts) == set(old_pts) and record["seeds"] == sorted(old.get("seeds") or []):
            return
    storage.write_json(path, record)


def _bits_list(cfg, bits_used) -> list[int]:
    """The bit counts to evaluate a point with: those of ``bits_used`` it can give (at most its
    code length, whole radix digits), always including its full length."""
    bits, s = int(cfg.net.bits), int(cfg.net.radix).bit_length() - 1
    out = {bits}
    for b in bits_used:
        if 0 < int(b) <= bits and (bits - int(b)) % s == 0:
            out.add(int(b))
    return sorted(out)


def run(path: str, workdir: str, arg: str | None = None, overrides=(), solvers=None,
        bits_used=None, detections: str | None = None, train: bool = True,
        progress: bool = True, seeds=None) -> dict:
    """Train (resumably) and evaluate every point (at every seed, where seeds are given); write
    and return the collected results."""
    points = load_sweep(path, arg, overrides)
    spec = eval_spec(path)
    seeds = tuple(int(x) for x in (seeds if seeds is not None else spec["seeds"]))
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {seeds}: a seed is listed twice")
    solvers = tuple(solvers or spec["solvers"])
    for s in solvers:
        if s not in pnp.SOLVERS:
            raise ValueError(f"unknown solver {s!r}; choose from {pnp.SOLVERS}")
    bits_used = tuple(bits_used if bits_used is not None else spec["bits_used"])
    with storage.folder_lock(workdir, "sweep"):
        return _run(path, workdir, points, spec, seeds, solvers, bits_used, detections, train,
                    arg, overrides, progress)


def _run(path, workdir, points, spec, seeds, solvers, bits_used, detections, train, arg,
         overrides, progress) -> dict:
    _check_record(workdir, {"config": os.path.abspath(path), "config_arg": arg,
                            "base_overrides": list(overrides), "seeds": list(seeds),
                            "points": [{"name": p["name"], "overrides": p["overrides"]}
                                       for p in points]})
    rows, per_bit = [], {}  # per_bit: {point: [per-bit error rates of each evaluated seed]}
    units = [(p, s) for p in points for s in (seeds or (None,))]
    for i, (p, seed) in enumerate(units):
        cfg, pdir = p["config"], os.path.join(workdir, p["name"])
        if seed is not None:
            cfg, pdir = seeded(cfg, seed), os.path.join(pdir, f"seed-{seed}")
        if progress:
            at = "" if seed is None else f" seed {seed}"
            print(f"[sweep] {i + 1}/{len(units)}: {p['name']}{at} {p['overrides']}",
                  file=sys.stderr, flush=True)
        if train:
            loop.train_all(cfg, pdir, validation.make_validator, progress)
        elif not _finished(cfg, pdir):
            print(f"[sweep] {p['name']}: not trained yet, skipped (--no-train)", file=sys.stderr)
            continue
        first = True
        for solver in solvers:
            for b in _bits_list(cfg, bits_used):
                out = os.path.join(pdir, "eval", f"{solver}_bits{b}")
                res = storage.read_json_result(os.path.join(out, "results.json"))
                if res is None:  # absent, or left unreadable by a kill: (re)done
                    storage.sweep_temporaries(out)
                    res = report.run(cfg, pdir, detections, solver,
                                     ignore_bits=int(cfg.net.bits) - b,
                                     out_dir=out, progress=progress,
                                     labels=first and b == int(cfg.net.bits))
                if b == int(cfg.net.bits) and first:
                    rates = [v["per_bit_error"] for v in res["objects"].values()
                             if v["per_bit_error"]]
                    per_bit.setdefault(p["name"], [])
                    if rates:
                        per_bit[p["name"]].append(np.mean(np.array(rates), 0))
                    first = False
                m = res["mean"]
                rows.append({"point": p["name"], "seed": -1 if seed is None else seed,
                             "overrides": json.dumps(p["overrides"]),
                             "solver": solver, "bits_used": b, "bits": int(cfg.net.bits),
                             "radix": int(cfg.net.radix), **{k: m[k] for k in (
                                 "add_s_recall", "auc_add_s", "auc_add_s_or_add", "instances")}})
    result = {"points": [p["name"] for p in points], "solvers": list(solvers), "rows": rows,
              "seeds": list(seeds),
              # the mean over a point's seeds (with seeds every point is listed, None if none ran)
              "per_bit_error": {n: np.mean(np.array(per_bit[n]), 0).tolist() if per_bit.get(n)
                                else None for n in ([p["name"] for p in points] if seeds
                                                    else per_bit)}}
    if seeds:
        result["seed_stats"] = seed_stats(result)
        result["plateaus"] = plateaus(result)
    write_results(workdir, result)
    return result


def seed_stats(result: dict, metric: str = "add_s_recall") -> list[dict]:
    """Per (point, solver, bits used): the :func:`stats.summary` of ``metric`` over seeds and the
    paired difference from the first point (the reference) over their common seeds."""
    rows, ref = result["rows"], result["points"][0]
    by: dict = {}
    for r in rows:
        by.setdefault((r["point"], r["solver"], r["bits_used"]), {})[r["seed"]] = r[metric]
    out = []
    for (point, solver, b), vals in by.items():
        entry = {"point": point, "solver": solver, "bits_used": b, "metric": metric,
                 "per_seed": {str(k): v for k, v in sorted(vals.items())},
                 **stats.summary(vals.values()).as_dict()}
        base = by.get((ref, solver, b))
        if point != ref and base and set(base) & set(vals):
            d = stats.paired(base, vals)
            entry["vs_reference"] = {"reference": ref, **d.as_dict(),
                                     "verdict": stats.verdict(d, +1)}
        out.append(entry)
    return out


def plateaus(result: dict, tol: float = 0.01) -> dict:
    """Per point read with several bit counts (first solver): the :func:`stats.plateau` of
    ADD(-S) recall against bits used, each count paired by seed with the full code."""
    s0, out = result["solvers"][0], {}
    for p in result["points"]:
        curve: dict = {}
        for r in result["rows"]:
            if r["point"] == p and r["solver"] == s0:
                curve.setdefault(r["bits_used"], {})[r["seed"]] = r["add_s_recall"]
        if len(curve) > 1:
            full = max(r["bits"] for r in result["rows"] if r["point"] == p)
            out[p] = stats.plateau(curve, full, tol).as_dict()
    return out


def _finished(cfg, pdir: str) -> bool:
    for obj_id in cfg.objects:
        mngr = checkpoint.manager(os.path.join(pdir, f"obj_{int(obj_id):06d}"))
        step = mngr.latest_step()
        mngr.close()
        if step is None or step < cfg.num_steps:
            return False
    return True


def _cell(e: dict) -> str:
    """mean +- sd [95 % interval] (n), in percent."""
    if e["n"] < 2:
        return f"{100 * e['mean']:.1f} (1 seed)"
    return (f"{100 * e['mean']:.1f} +- {100 * e['std']:.1f} [{100 * e['lo']:.1f}, "
            f"{100 * e['hi']:.1f}] ({e['n']})")


def seed_tables(result: dict) -> list[str]:
    """Markdown over seeds: ADD(-S) per point x solver (all bits), the paired differences from the
    first point, and per point x bits used (first solver)."""
    st, pts, solvers = result["seed_stats"], result["points"], result["solvers"]
    bits = {r["point"]: r["bits"] for r in result["rows"]}
    full = {(e["point"], e["solver"]): e for e in st if e["bits_used"] == bits.get(e["point"])}
    out = ["### ADD(-S) recall % over seeds (all bits): mean +- sd [95 % interval] (seeds)", "",
           "| point | " + " | ".join(solvers) + " |", "|---" * (len(solvers) + 1) + "|"]
    for p in pts:
        out.append(f"| {p} | " + " | ".join(_cell(full[(p, s)]) if (p, s) in full else "-"
                                          for s in solvers) + " |")
    diffs = [e for e in st if "vs_reference" in e]
    if diffs:
        out += ["", f"### Paired difference from {pts[0]} (ADD(-S) recall points, the seeds both "
                "have)", "", "| point | solver | bits used | mean | 95 % interval | seeds | "
                f"point > {pts[0]}? |", "|---|---|---|---|---|---|---|"]
        for e in sorted(diffs, key=lambda e: (pts.index(e["point"]), e["solver"], -e["bits_used"])):
            d = e["vs_reference"]
            lo, hi = ((f"{100 * d['lo']:+.1f}", f"{100 * d['hi']:+.1f}") if d["n"] > 1
                      else ("-", "-"))
            out.append(f"| {e['point']} | {e['solver']} | {e['bits_used']} "
                       f"| {100 * d['mean']:+.1f} | [{lo}, {hi}] | {d['n']} | {d['verdict']} |")
    s0 = solvers[0]
    used = sorted({e["bits_used"] for e in st if e["solver"] == s0})
    if len(used) > 1:
        by = {(e["point"], e["bits_used"]): e for e in st if e["solver"] == s0}
        out += ["", f"### ADD(-S) recall % by bits used over seeds ({s0}; Fig. 4b): mean "
                "[95 % interval]", "", "| point | " + " | ".join(str(b) for b in used) + " |",
                "|---" * (len(used) + 1) + "|"]
        for p in pts:
            cells = []
            for b in used:
                e = by.get((p, b))
                cells.append("-" if e is None else f"{100 * e['mean']:.1f}" + (
                    f" [{100 * e['lo']:.1f}, {100 * e['hi']:.1f}]" if e["n"] > 1 else ""))
            out.append(f"| {p} | " + " | ".join(cells) + " |")
    if result.get("plateaus"):
        out += ["", f"### Where the bits-used curve flattens ({s0}): each bit count paired by "
                "seed with the full code", "", "| point | full code | flat from (95 % interval "
                "of the gap reaches 0) | flat from (mean gap within "
                f"{100 * next(iter(result['plateaus'].values()))['tol']:.0f} point) | gap one bit "
                "before (mean [95 % interval]) |", "|---|---|---|---|---|"]
        for p, pl in result["plateaus"].items():
            before = pl["gaps"].get(str(pl["from_interval"] - 1))
            gap = "-" if before is None else f"{100 * before['mean']:+.1f}" + (
                f" [{100 * before['lo']:+.1f}, {100 * before['hi']:+.1f}]"
                if before["n"] > 1 else "")
            out.append(f"| {p} | {pl['full']} | {pl['from_interval']} | {pl['from_mean']} | "
                       f"{gap} |")
    return out


def tables(result: dict) -> str:
    """Markdown: ADD(-S) by point x solver (all bits), by point x bits used (first solver), and
    the error rate per bit position; over seeds where the sweep has them."""
    rows, pts = result["rows"], result["points"]
    if result.get("seeds"):
        return "\n".join(seed_tables(result) + _per_bit_table(result)) + "\n"
    full = {(r["point"], r["solver"]): r for r in rows if r["bits_used"] == r["bits"]}
    out = ["### ADD(-S) recall % (all bits)", "",
           "| point | " + " | ".join(result["solvers"]) + " |",
           "|---" * (len(result["solvers"]) + 1) + "|"]
    for p in pts:
        cells = [f"{100 * full[(p, s)]['add_s_recall']:.1f}" if (p, s) in full else "-"
                 for s in result["solvers"]]
        out.append(f"| {p} | " + " | ".join(cells) + " |")
    s0 = result["solvers"][0]
    used = sorted({r["bits_used"] for r in rows if r["solver"] == s0})
    if len(used) > 1:
        by = {(r["point"], r["bits_used"]): r for r in rows if r["solver"] == s0}
        out += ["", f"### ADD(-S) recall % by bits used ({s0}; Fig. 4b)", "",
                "| point | " + " | ".join(str(b) for b in used) + " |",
                "|---" * (len(used) + 1) + "|"]
        for p in pts:
            out.append(f"| {p} | " + " | ".join(
                f"{100 * by[(p, b)]['add_s_recall']:.1f}" if (p, b) in by else "-"
                for b in used) + " |")
    return "\n".join(out + _per_bit_table(result)) + "\n"


def _per_bit_table(result: dict) -> list[str]:
    out = []
    pb = {p: v for p, v in result["per_bit_error"].items() if v}
    if pb:
        n = max(len(v) for v in pb.values())
        out += ["", "### Error rate per bit position (test split, GT visible mask; Fig. 4c)", "",
                "| point | " + " | ".join(str(j) for j in range(1, n + 1)) + " |",
                "|---" * (n + 1) + "|"]
        for p, v in pb.items():
            out.append(f"| {p} | "
                       + " | ".join([f"{x:.3f}" for x in v] + ["-"] * (n - len(v))) + " |")
    return out


def write_results(workdir: str, result: dict) -> None:
    """The sweep's tables, CSV, JSON and plots, each written whole (:mod:`zebrajax.storage`)."""
    storage.write_text(os.path.join(workdir, "results.md"), tables(result))
    keys = ("point", "seed", "solver", "bits_used", "bits", "radix", "add_s_recall", "auc_add_s",
            "auc_add_s_or_add", "instances", "overrides")
    lines = [",".join(keys) + "\n"]
    for r in result["rows"]:
        vals = [f"{r[k]:.4f}" if isinstance(r[k], float) else str(r[k]) for k in keys[:-1]]
        lines.append(",".join(vals) + ",\"" + r["overrides"].replace('"', '""') + "\"\n")
    storage.write_text(os.path.join(workdir, "results.csv"), "".join(lines))
    storage.write_json(os.path.join(workdir, "results.json"), result)
    _plots(workdir, result)


def _plots(workdir: str, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s0 = result["solvers"][0]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for p in result["points"]:
        if result.get("seeds"):  # mean over seeds, the 95 % interval as error bars
            es = sorted((e["bits_used"], e) for e in result["seed_stats"]
                        if e["point"] == p and e["solver"] == s0)
            if es:
                b = [x for x, _ in es]
                m, lo, hi = np.array([_pct(e) for _, e in es]).T
                line = ax.errorbar(b, m, yerr=[m - lo, hi - m], fmt="o-", capsize=3, label=p)
                pl = result.get("plateaus", {}).get(p)
                if pl and pl["from_interval"] < pl["full"]:
                    ax.axvline(pl["from_interval"], ls="--", lw=1, color=line[0].get_color(),
                               label=f"{p}: flat from {pl['from_interval']} bits")
            continue
        pr = sorted((r["bits_used"], r["add_s_recall"]) for r in result["rows"]
                    if r["point"] == p and r["solver"] == s0)
        if pr:
            ax.plot([b for b, _ in pr], [100 * a for _, a in pr], "o-", label=p)
    ax.set_xlabel("bits used")
    ax.set_ylabel("ADD(-S) recall %")
    ax.set_title(f"ADD(-S) vs bits used ({s0})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    storage.write_figure(os.path.join(workdir, "bits_used.png"), fig)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for p, v in result["per_bit_error"].items():
        if v:
            ax.plot(range(1, len(v) + 1), v, "o-", label=p)
    ax.set_xlabel("bit position (1 = coarsest)")
    ax.set_ylabel("error rate")
    ax.set_title("error rate per bit position")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    storage.write_figure(os.path.join(workdir, "bit_errors.png"), fig)
    plt.close(fig)
    _points_plot(plt, workdir, result)


def _pct(e: dict) -> tuple[float, float, float]:
    """A :func:`seed_stats` entry's mean and 95 % interval in %; the interval is the mean itself
    for one seed."""
    m = 100 * e["mean"]
    return (m, 100 * e["lo"], 100 * e["hi"]) if e["n"] > 1 else (m, m, m)


def _points_plot(plt, workdir: str, result: dict) -> None:
    """``points.png``: ADD(-S) per point and solver at each point's full code (the paper's
    Table 1 as a figure): the mean over seeds with its 95 % interval, and every seed as a dot."""
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    solvers, points = result["solvers"], result["points"]
    entries = result.get("seed_stats") or seed_stats(result)
    width = 0.8 / max(len(solvers), 1)
    for j, s in enumerate(solvers):
        xs, bars = [], []
        for i, p in enumerate(points):
            es = [e for e in entries if e["point"] == p and e["solver"] == s]
            if not es:
                continue
            e = max(es, key=lambda e: e["bits_used"])  # the point's full code
            x = i + (j - (len(solvers) - 1) / 2) * width
            dots = [100 * v for v in e["per_seed"].values()]
            ax.plot([x] * len(dots), dots, ".", color="0.5", ms=5, zorder=1)
            xs.append(x)
            bars.append(_pct(e))
        if xs:
            m, lo, hi = np.array(bars).T
            ax.errorbar(xs, m, yerr=[m - lo, hi - m], fmt="o", capsize=3, label=s, zorder=2)
    ax.set_xticks(range(len(points)))
    ax.set_xticklabels(points, fontsize=8)
    ax.set_ylabel("ADD(-S) recall %")
    n_seeds = len(result.get("seeds") or [])
    ax.set_title("ADD(-S) per point" + (f" (mean, 95 % interval, {n_seeds} seeds as dots)"
                                        if n_seeds > 1 else ""), fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    fig.tight_layout()
    storage.write_figure(os.path.join(workdir, "points.png"), fig)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.sweep",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("config",
                   help="a sweep config (get_config + sweep), e.g. experiments/ablation_radix.py")
    p.add_argument("overrides", nargs="*", help="key=value overrides applied to every point")
    p.add_argument("--workdir", default=None, help="default runs/<config file name>[_<config arg>]")
    p.add_argument("--config-arg", default=None, help="argument of get_config(arg) and sweep(arg)")
    p.add_argument("--solvers", default=None,
                   help="comma-separated (default: the config's SWEEP_EVAL)")
    p.add_argument("--bits-used", default=None, help="comma-separated bit counts for truncation")
    p.add_argument("--detections", default=None, help="BOP'22 or legacy detections for evaluation")
    p.add_argument("--no-train", action="store_true", help="only evaluate points already trained")
    p.add_argument("--seeds", default=None,
                   help="comma-separated seeds: every point at each (default: SWEEP_EVAL's)")
    args = p.parse_intermixed_args(argv)
    stem = os.path.splitext(os.path.basename(args.config))[0]
    workdir = args.workdir or os.path.join(
        "runs", stem + (f"_{args.config_arg}" if args.config_arg else ""))
    solvers = args.solvers.split(",") if args.solvers else None
    bits_used = [int(b) for b in args.bits_used.split(",")] if args.bits_used else None
    try:
        seeds = [int(x) for x in args.seeds.split(",") if x.strip()] if args.seeds else None
        result = run(args.config, workdir, args.config_arg, args.overrides, solvers, bits_used,
                     args.detections, train=not args.no_train, seeds=seeds)
    except config_lib.USER_ERRORS as e:
        return config_lib.cli_error(e)
    print(tables(result))
    print(f"results: {workdir}/results.md, results.csv, bits_used.png, bit_errors.png, points.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())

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

Results: ``{workdir}/results.md`` (tables shaped like the paper's: rows = points, columns =
solvers; rows = points, columns = bits used; error rate per bit position), ``results.csv`` (one
row per point x solver x bits used) and the plots ``bits_used.png`` (ADD(-S) vs bits used) and
``bit_errors.png`` (error rate per bit position, the paper's Fig. 4c).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from zebrajax import config as config_lib
from zebrajax.evaluation import report, validation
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
        raise ValueError(f"{path}: a sweep config must define sweep(arg=None) yielding override dicts")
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
    unknown = set(spec) - {"solvers", "bits_used"}
    if unknown:
        raise ValueError(f"{path}: SWEEP_EVAL has unknown keys {sorted(unknown)}")
    return {"solvers": tuple(spec.get("solvers", DEFAULT_SOLVERS)),
            "bits_used": tuple(spec.get("bits_used", ()))}


def _check_record(workdir: str, record: dict) -> None:
    """Write sweep.json, or check the existing one declares the same points."""
    path = os.path.join(workdir, SWEEP_FILE)
    if os.path.isfile(path):
        with open(path) as f:
            old = json.load(f)
        old_pts = {p["name"]: p["overrides"] for p in old["points"]}
        new_pts = {p["name"]: p["overrides"] for p in record["points"]}
        changed = [n for n in new_pts if n in old_pts and old_pts[n] != new_pts[n]]
        if changed or old.get("base_overrides") != record["base_overrides"]:
            raise ValueError(f"{path}: this workdir holds a different sweep (points {changed or ''}"
                             f" base overrides {old.get('base_overrides')} vs "
                             f"{record['base_overrides']}); use another --workdir")
        if set(new_pts) == set(old_pts):
            return
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(record, f, indent=1)
    os.replace(tmp, path)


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
        progress: bool = True) -> dict:
    """Train (resumably) and evaluate every point; write and return the collected results."""
    points = load_sweep(path, arg, overrides)
    spec = eval_spec(path)
    solvers = tuple(solvers or spec["solvers"])
    for s in solvers:
        if s not in pnp.SOLVERS:
            raise ValueError(f"unknown solver {s!r}; choose from {pnp.SOLVERS}")
    bits_used = tuple(bits_used if bits_used is not None else spec["bits_used"])
    os.makedirs(workdir, exist_ok=True)
    _check_record(workdir, {"config": os.path.abspath(path), "config_arg": arg,
                            "base_overrides": list(overrides),
                            "points": [{"name": p["name"], "overrides": p["overrides"]}
                                       for p in points]})
    rows, per_bit = [], {}
    for i, p in enumerate(points):
        cfg, pdir = p["config"], os.path.join(workdir, p["name"])
        if progress:
            print(f"[sweep] point {i + 1}/{len(points)}: {p['name']} {p['overrides']}",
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
                res_path = os.path.join(out, "results.json")
                if os.path.isfile(res_path):
                    with open(res_path) as f:
                        res = json.load(f)
                else:
                    res = report.run(cfg, pdir, detections, solver, ignore_bits=int(cfg.net.bits) - b,
                                       out_dir=out, progress=progress,
                                       labels=first and b == int(cfg.net.bits))
                if b == int(cfg.net.bits) and first:
                    rates = [v["per_bit_error"] for v in res["objects"].values() if v["per_bit_error"]]
                    per_bit[p["name"]] = np.mean(np.array(rates), 0).tolist() if rates else None
                    first = False
                m = res["mean"]
                rows.append({"point": p["name"], "overrides": json.dumps(p["overrides"]),
                             "solver": solver, "bits_used": b, "bits": int(cfg.net.bits),
                             "radix": int(cfg.net.radix), **{k: m[k] for k in (
                                 "add_s_recall", "auc_add_s", "auc_add_s_or_add", "instances")}})
    result = {"points": [p["name"] for p in points], "solvers": list(solvers), "rows": rows,
              "per_bit_error": per_bit}
    write_results(workdir, result)
    return result


def _finished(cfg, pdir: str) -> bool:
    for obj_id in cfg.objects:
        mngr = checkpoint.manager(os.path.join(pdir, f"obj_{int(obj_id):06d}"))
        step = mngr.latest_step()
        mngr.close()
        if step is None or step < cfg.num_steps:
            return False
    return True


def tables(result: dict) -> str:
    """Markdown: ADD(-S) by point x solver (all bits), by point x bits used (first solver), and
    the error rate per bit position."""
    rows, pts = result["rows"], result["points"]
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
                "| point | " + " | ".join(str(b) for b in used) + " |", "|---" * (len(used) + 1) + "|"]
        for p in pts:
            out.append(f"| {p} | " + " | ".join(
                f"{100 * by[(p, b)]['add_s_recall']:.1f}" if (p, b) in by else "-" for b in used) + " |")
    pb = {p: v for p, v in result["per_bit_error"].items() if v}
    if pb:
        n = max(len(v) for v in pb.values())
        out += ["", "### Error rate per bit position (test split, GT visible mask; Fig. 4c)", "",
                "| point | " + " | ".join(str(j) for j in range(1, n + 1)) + " |", "|---" * (n + 1) + "|"]
        for p, v in pb.items():
            out.append(f"| {p} | " + " | ".join([f"{x:.3f}" for x in v] + ["-"] * (n - len(v))) + " |")
    return "\n".join(out) + "\n"


def write_results(workdir: str, result: dict) -> None:
    with open(os.path.join(workdir, "results.md"), "w") as f:
        f.write(tables(result))
    keys = ("point", "solver", "bits_used", "bits", "radix", "add_s_recall", "auc_add_s",
            "auc_add_s_or_add", "instances", "overrides")
    with open(os.path.join(workdir, "results.csv"), "w") as f:
        f.write(",".join(keys) + "\n")
        for r in result["rows"]:
            vals = [f"{r[k]:.4f}" if isinstance(r[k], float) else str(r[k]) for k in keys[:-1]]
            f.write(",".join(vals) + ",\"" + r["overrides"].replace('"', '""') + "\"\n")
    with open(os.path.join(workdir, "results.json"), "w") as f:
        json.dump(result, f, indent=1)
    _plots(workdir, result)


def _plots(workdir: str, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s0 = result["solvers"][0]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for p in result["points"]:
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
    fig.savefig(os.path.join(workdir, "bits_used.png"))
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
    fig.savefig(os.path.join(workdir, "bit_errors.png"))
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.sweep", description=__doc__.split("\n\n")[0])
    p.add_argument("config", help="a sweep config (get_config + sweep), e.g. experiments/ablation_radix.py")
    p.add_argument("overrides", nargs="*", help="key=value overrides applied to every point")
    p.add_argument("--workdir", default=None, help="default runs/<config file name>[_<config arg>]")
    p.add_argument("--config-arg", default=None, help="argument of get_config(arg) and sweep(arg)")
    p.add_argument("--solvers", default=None, help="comma-separated (default: the config's SWEEP_EVAL)")
    p.add_argument("--bits-used", default=None, help="comma-separated bit counts for truncation")
    p.add_argument("--detections", default=None, help="BOP'22 or legacy detections for evaluation")
    p.add_argument("--no-train", action="store_true", help="only evaluate points already trained")
    args = p.parse_intermixed_args(argv)
    stem = os.path.splitext(os.path.basename(args.config))[0]
    workdir = args.workdir or os.path.join("runs", stem + (f"_{args.config_arg}" if args.config_arg else ""))
    solvers = args.solvers.split(",") if args.solvers else None
    bits_used = [int(b) for b in args.bits_used.split(",")] if args.bits_used else None
    try:
        result = run(args.config, workdir, args.config_arg, args.overrides, solvers, bits_used,
                     args.detections, train=not args.no_train)
    except config_lib.USER_ERRORS as e:
        return config_lib.cli_error(e)
    print(tables(result))
    print(f"results: {workdir}/results.md, results.csv, bits_used.png, bit_errors.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())

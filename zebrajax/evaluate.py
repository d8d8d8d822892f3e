"""Evaluation: ``python -m zebrajax.evaluate CONFIG --workdir DIR``.

    python -m zebrajax.evaluate experiments/lmo.py --workdir runs/lmo \\
        --detections lmo-detections/maskrcnn_pbr_bop22_lmo-test_subset.json --solver ransac_epnp
    python -m zebrajax.evaluate experiments/lmo.py --workdir runs/check --codes-from-labels

See :mod:`zebrajax.evaluation.report` for what is scored and written.
"""

from __future__ import annotations

import argparse
import sys

from zebrajax import config as config_lib
from zebrajax.evaluation import report
from zebrajax.pose import pnp


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.evaluate",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    p.add_argument("--workdir", required=True, help="the training workdir (holds obj_XXXXXX/)")
    p.add_argument("--detections", default=None, help="BOP'22 or legacy detection JSON")
    p.add_argument("--solver", default=None, choices=pnp.SOLVERS,
                   help="default: the config's pnp.solver (threshold etc.: pnp.* overrides)")
    p.add_argument("--codes-from-labels", action="store_true",
                   help="ground-truth code maps and visible masks instead of the network")
    p.add_argument("--ignore-bits", type=int, default=0)
    p.add_argument("--checkpoint", default="auto", type=config_lib.checkpoint_arg,
                   help="auto (the best by validation if training kept one, else the last), "
                        "best, last, or a step number (a learning curve's point)")
    p.add_argument("--targets", default="auto",
                   help="auto (bop19 where test_targets_bop19.json exists), bop19, all, or a "
                        "file: BOP targets JSON, keyframe.txt, or a detection file's images")
    p.add_argument("--config-arg", default=None)
    p.add_argument("--out", default=None, help="output folder (default WORKDIR/eval_SPLIT)")
    p.add_argument("--no-labels", action="store_true",
                   help="do not render ground-truth code maps of the test split (no per-bit "
                        "errors)")
    args = p.parse_intermixed_args(argv)
    try:
        cfg = config_lib.load(args.config, args.overrides, args.config_arg)
        result = report.run(cfg, args.workdir, args.detections, args.solver, args.codes_from_labels,
                     args.ignore_bits, args.out, labels=not args.no_labels,
                     checkpoint=args.checkpoint, targets=args.targets)
    except config_lib.USER_ERRORS as e:
        return config_lib.cli_error(e)
    print(report.format_table(result))
    by_visib = ", ".join(f"{k}: {100 * r:.1f} % of {n}"
                         for k, (r, n) in result["mean"]["recall_by_visib"].items())
    print(f"ADD(-S) recall by visib_fract (all instances): {by_visib}")
    b19 = result["mean"]["bop19"]
    print(f"AR_MSSD {b19['ar_mssd']:.3f}, AR_MSPD {b19['ar_mspd']:.3f}, {b19['label']}")
    print(f"mean ADD(-S) recall: {100 * result['mean']['add_s_recall']:.1f} % "
          f"({result['mean']['instances']} instances, targets {result['targets']}, "
          f"{result['solver']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

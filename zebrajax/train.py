"""Training: ``python -m zebrajax.train CONFIG [--workdir DIR] [key=value ...]``.

    python -m zebrajax.train experiments/ycbv.py --workdir runs/ycbv dataset_root=/data/bop/ycbv
    python -m zebrajax.train experiments/quickstart.py          # CPU-sized, synthetic demo data

Prepares the data (synthesis if configured, encodings, code maps), then trains one network per
object (``objects`` in the config) in ``{workdir}/obj_{id:06d}/``, or with
``objects_per_network=all`` one network for all of them in ``{workdir}/all_objects/``
(:mod:`zebrajax.training.loop`).
Re-running the same command resumes from the newest checkpoint; a finished object is skipped.
A resumed run whose config differs in a field that changes the result is an error listing the
fields, unless ``--allow-config-change`` names them (:mod:`zebrajax.training.resume`).
With ``val_every`` and ``val_split`` set, the network is scored (ADD(-S) recall on GT boxes) every
``val_every`` steps and the best one so far is kept in ``obj_XXXXXX/best/`` with ``best.json``
(:mod:`zebrajax.evaluation.validation`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from zebrajax import config as config_lib
from zebrajax.evaluation import validation
from zebrajax.training import loop


def train_and_evaluate(cfg, workdir: str, progress: bool = True, allow_config_change=()) -> dict:
    """What the command does, as a function: prepare, then train every object (validating where
    the config says); returns {obj_id: last metrics}."""
    return loop.train_all(cfg, workdir, validation.make_validator, progress, allow_config_change)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.train",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("config", help="experiment file with get_config(), e.g. experiments/ycbv.py")
    p.add_argument("overrides", nargs="*", help="key=value overrides, e.g. num_steps=1000")
    p.add_argument("--workdir", default=None, help="output folder (default runs/<config name>)")
    p.add_argument("--config-arg", default=None, help="argument passed to get_config(arg)")
    p.add_argument("--allow-config-change", default="",
                   help="comma-separated config fields that may differ from the saved run's "
                        "when resuming (any other result-changing difference is an error)")
    args = p.parse_intermixed_args(argv)  # options may come before or after the overrides
    try:
        cfg = config_lib.load(args.config, args.overrides, args.config_arg)
    except config_lib.USER_ERRORS as e:
        return config_lib.cli_error(e)
    workdir = args.workdir or os.path.join(
        "runs", os.path.splitext(os.path.basename(args.config))[0])
    try:
        allowed = tuple(k.strip() for k in args.allow_config_change.split(",") if k.strip())
        results = train_and_evaluate(cfg, workdir, allow_config_change=allowed)
    except (loop.TrainingDiverged, *config_lib.USER_ERRORS) as e:
        return config_lib.cli_error(e, 1)
    print(json.dumps({"workdir": workdir, "objects": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

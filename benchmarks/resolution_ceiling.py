"""The resolution ceiling: what a perfect network could pose at each crop size and code length.

    python benchmarks/resolution_ceiling.py experiments/lmo_real_one.py \\
        --real ../shared/data/lmo-6D_Pose-yufu-wang/lmo \\
        --detections ../shared/data/lmo-detections/maskrcnn_pbr_bop22_lmo-test_subset.json \\
        --sizes 64,80,96,128 --bits 8 --also 80:6,80:10 [--set KEY=VALUE ...]

For each (input size, bits): ``zebrajax.evaluate --codes-from-labels`` (the ground-truth code maps
and visible masks through the crop of that size, the output at half of it, lookup and PnP) on the
config's held-out synthetic split (ground-truth boxes) and on the real images with detections,
into ``--out/{size}_{bits}_{synth,real}`` (skipped where ``results.json`` exists).  Prints, per
object, ADD(-S) recall, AR_MSSD and AR_MSPD over the object's own targets.  The same detections
and PnP settings as the network's evaluation, so the gap between a network and this table is the
network's, not the geometry's.
"""

from __future__ import annotations

import argparse
import os

from zebrajax import config, storage
from zebrajax.evaluation import report


def _point(cfg_path, arg, out, overrides, detections):
    """One evaluation: its results.json where a finished run left one, else (absent, or
    unreadable after a kill: a warning names it) evaluated anew."""
    done = storage.read_json_result(os.path.join(out, "results.json"))
    if done is not None:
        return done
    storage.sweep_temporaries(out)
    cfg = config.load(cfg_path, overrides, arg)
    return report.run(cfg, "", detections, codes_from_labels=True, out_dir=out, progress=False)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("--real", required=True, help="the real BOP dataset folder (test split)")
    p.add_argument("--detections", required=True)
    p.add_argument("--sizes", default="64,80,96,128", help="input (crop) sizes")
    p.add_argument("--bits", default="8", help="code lengths, each at every size")
    p.add_argument("--also", default="", help="more size:bits pairs, e.g. 80:6,80:10")
    p.add_argument("--out", default="runs/resolution_ceiling")
    p.add_argument("--config-arg", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    pairs = [(int(s), int(b)) for b in args.bits.split(",") for s in args.sizes.split(",")]
    pairs += [tuple(int(x) for x in a.split(":")) for a in args.also.split(",") if a]
    cfg = config.load(args.config, args.set, args.config_arg)
    rows = []
    for size, bits in dict.fromkeys(pairs):
        ov = args.set + [f"input_size={size}", f"net.bits={bits}"]
        synth = _point(args.config, args.config_arg, os.path.join(args.out, f"{size}_{bits}_synth"),
                       ov, None)
        real = _point(args.config, args.config_arg, os.path.join(args.out, f"{size}_{bits}_real"),
                      ov + [f"dataset_root={args.real}"], args.detections)
        for obj in cfg.objects:
            s, r = synth["objects"][str(obj)], real["objects"][str(obj)]
            rows.append((obj, size, bits, s, r))
            print(f"obj {obj} {size} px {bits} bits: synthetic ADD(-S) "
                  f"{100 * s['add_s_recall']:.1f} %, real {100 * r['add_s_recall']:.1f} %",
                  flush=True)
    print("| obj | input px | bits | synthetic: instances / ADD(-S) % / AR_MSSD / AR_MSPD "
          "| real (detections): instances / ADD(-S) % / AR_MSSD / AR_MSPD |")
    print("|---|---|---|---|---|")
    for obj, size, bits, s, r in rows:
        cell = lambda v: (f"{v['instances']} / {100 * v['add_s_recall']:.1f} / "  # noqa: E731
                          f"{v['ar_mssd']:.3f} / {v['ar_mspd']:.3f}")
        print(f"| {obj} | {size} | {bits} | {cell(s)} | {cell(r)} |")
    storage.write_json(os.path.join(args.out, "ceiling.json"),
                       [{"obj": o, "input_size": sz, "bits": b, "synth": s, "real": r}
                        for o, sz, b, s, r in rows])


if __name__ == "__main__":
    main()

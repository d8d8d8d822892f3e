"""BOP results CSV (``scene_id,im_id,obj_id,score,R,t,time``: the BOP19 submission format)."""

from __future__ import annotations

import csv

import numpy as np

from zebrajax import storage


def write_bop_csv(path: str, rows) -> None:
    """Write BOP results: rows of dicts with scene_id, im_id, obj_id, score, R (3, 3), t (3,) mm,
    time (s for the whole image, -1 = unknown).  Failed estimates must not be passed."""
    lines = ["scene_id,im_id,obj_id,score,R,t,time\n"]
    for r in rows:
        R = " ".join(f"{x:.8f}" for x in np.asarray(r["R"], np.float64).reshape(-1))
        t = " ".join(f"{x:.6f}" for x in np.asarray(r["t"], np.float64).reshape(-1))
        lines.append(f"{int(r['scene_id'])},{int(r['im_id'])},{int(r['obj_id'])},"
                     f"{float(r['score']):.6f},{R},{t},{float(r.get('time', -1)):.6f}\n")
    storage.write_text(path, "".join(lines))


def read_bop_csv(path: str) -> list[dict]:
    """Read a BOP results CSV (a UTF-8 BOM is tolerated, as by the toolkit)."""
    out = []
    with open(path, encoding="utf-8-sig") as f:
        for row in csv.DictReader(f):
            out.append({"scene_id": int(row["scene_id"]), "im_id": int(row["im_id"]),
                        "obj_id": int(row["obj_id"]), "score": float(row["score"]),
                        "R": np.array(row["R"].split(), float).reshape(3, 3),
                        "t": np.array(row["t"].split(), float), "time": float(row["time"])})
    return out

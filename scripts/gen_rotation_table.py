#!/usr/bin/env python3
"""Writes crates/bridgevla-geom/tests/data/scipy_rotations.json: rotations computed by scipy,
the independent reference for bridgevla-geom's Euler angles and rotation bins.

Run once by hand (`pip install scipy numpy`); the tests read the committed JSON and never
need Python. The bin rule is the reference implementation's: Euler 'xyz' in degrees, pitch
within (89, 91) snapped to +-90, plus 180, divided by 5, numpy's round-half-to-even, 72 -> 0.
"""
import json
import pathlib
import warnings

import numpy as np
from scipy.spatial.transform import Rotation

RES = 5.0
OUT = pathlib.Path(__file__).resolve().parent.parent / "crates/bridgevla-geom/tests/data/scipy_rotations.json"


def canonical(q):
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def bins_of(q):
    euler = Rotation.from_quat(q).as_euler("xyz", degrees=True)
    if 89 < euler[1] < 91:
        euler[1] = 90
    elif -91 < euler[1] < -89:
        euler[1] = -90
    disc = np.around((euler + 180) / RES).astype(int)
    disc[disc == int(360 / RES)] = 0
    return disc


def main():
    rng = np.random.default_rng(20261212)
    quats = [rng.normal(size=4) for _ in range(240)]
    # Hand-picked cases: identity, quarter and half turns, gimbal lock and its neighbourhood,
    # angles on bin boundaries.
    specials = [
        [0, 0, 0], [90, 0, 0], [0, 90, 0], [0, -90, 0], [0, 0, 90], [180, 0, 0],
        [0, 0, 180], [-180, 0, 0], [30, 90, 10], [30, -90, 10], [45, 89.5, -20],
        [45, -89.5, -20], [12, 90.0 - 1e-9, 7], [2.5, 7.5, -2.5], [92.5, 12.5, 177.5],
        [-177.5, 42.5, -92.5], [179.9, 0.1, -179.9], [10, 88.9, 20], [-60, -88.9, 150],
    ]
    for e in specials:
        quats.append(Rotation.from_euler("xyz", e, degrees=True).as_quat())
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal-lock warnings are expected
        for i, q in enumerate(quats):
            q = np.asarray(q, dtype=np.float64)
            if i % 3 == 0:
                q = -q  # exercise the sign normalisation
            qc = canonical(q)
            euler = Rotation.from_quat(qc).as_euler("xyz", degrees=True)
            b = bins_of(qc)
            bq = Rotation.from_euler("xyz", b * RES - 180, degrees=True).as_quat()
            fe = rng.uniform(-180, 180, size=3)
            fe[1] = rng.uniform(-90, 90)
            rows.append({
                "quat": q.tolist(),
                "euler_deg": euler.tolist(),
                "bins": b.tolist(),
                "bins_quat": bq.tolist(),
                "from_euler_deg": fe.tolist(),
                "from_euler_quat": Rotation.from_euler("xyz", fe, degrees=True).as_quat().tolist(),
            })
    import scipy
    OUT.write_text(json.dumps({"scipy": scipy.__version__, "resolution_deg": RES, "rows": rows}, indent=1))
    print(f"wrote {len(rows)} rows to {OUT}")


if __name__ == "__main__":
    main()

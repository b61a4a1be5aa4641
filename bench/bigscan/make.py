"""A 2-million-point barrel for `docs/BENCHMARKS.md`, "Big scans".

Writes DIR/csv (the virtual cell's set with its barrel replaced by 2 000 000
points on the same cylinder, σ 0.1 mm, CSV) and DIR/ply (the same points as
binary little-endian double PLY, written by hand). Needs numpy (the
bench/peers virtual environment has it).

    python bench/bigscan/make.py DIR
    /usr/bin/time -v target/release/toolcal calibrate DIR/csv --json --audit-dir /tmp/big-logs
"""

import pathlib
import shutil
import sys

import numpy as np

N = 2_000_000


def main():
    out = pathlib.Path(sys.argv[1])
    fixture = pathlib.Path(__file__).resolve().parents[2] / "fixtures" / "virtual-cell"
    b = np.loadtxt(fixture / "barrel_cylinder.csv", delimiter=",", comments="#", skiprows=2)
    c = b.mean(0)
    _, _, vt = np.linalg.svd(b - c)
    axis = vt[0]
    d = b - c
    t = d @ axis
    perp = d - np.outer(t, axis)
    r = np.linalg.norm(perp, axis=1).mean()
    e1 = perp[0] / np.linalg.norm(perp[0])
    e2 = np.cross(axis, e1)
    rng = np.random.default_rng(5)
    th = rng.uniform(-np.pi, np.pi, N)
    h = rng.uniform(t.min(), t.max(), N)
    p = c + np.outer(h, axis) + r * (np.outer(np.cos(th), e1) + np.outer(np.sin(th), e2))
    p += rng.normal(0.0, 0.1, p.shape)
    for kind in ("csv", "ply"):
        d = out / kind
        d.mkdir(parents=True, exist_ok=True)
        for name in ("flange_circle.csv", "flange_x_point.csv", "tool_tip.csv"):
            shutil.copy(fixture / name, d / name)
        toml = (fixture / "measurement.toml").read_text()
        if kind == "ply":
            toml = toml.replace('barrel_cylinder = "barrel_cylinder.csv"', 'barrel_cylinder = "barrel.ply"')
            head = (
                "ply\nformat binary_little_endian 1.0\ncomment units mm\n"
                f"element vertex {N}\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
            )
            with open(d / "barrel.ply", "wb") as f:
                f.write(head.encode())
                f.write(p.astype("<f8").tobytes())
        else:
            np.savetxt(d / "barrel_cylinder.csv", p, fmt="%.6f", delimiter=",", header="x,y,z", comments="")
        (d / "measurement.toml").write_text(toml)


if __name__ == "__main__":
    main()

"""The measurement-file formats, checked with independent writers.

Writes the virtual cell's measurement set (fixtures/virtual-cell) again as
PLY (ASCII, binary double, binary float32) with Python's `plyfile`, and as
E57 with `pye57` (the barrel split over two scans, the second with a pose),
runs `toolcal calibrate` on every set and on the CSV set, and checks that
each tframe is the CSV's within 0.002 mm and 0.0002 degrees (float32 PLY
within its own precision: 0.005 mm, 0.0005 degrees).

Usage: formats.py TOOLCAL_BINARY FIXTURE_DIR SCRATCH_DIR
"""

import json
import math
import pathlib
import subprocess
import sys

import numpy as np
import plyfile
import pye57

ROLES = ["flange_circle", "flange_x_point", "barrel_cylinder", "tool_tip"]


def read_csv(path):
    rows = []
    for line in path.read_text().splitlines():
        line = line.split("#")[0].strip()
        if not line or line.startswith("x"):
            continue
        rows.append([float(v) for v in line.split(",")])
    return np.array(rows)


def toml_without_files(fixture):
    out, skip = [], False
    for line in (fixture / "measurement.toml").read_text().splitlines():
        if line.startswith("["):
            skip = line.strip() == "[files]"
        if not skip:
            out.append(line)
    return "\n".join(out) + "\n"


def write_set(directory, fixture, ext, writer, extra=""):
    directory.mkdir(parents=True, exist_ok=True)
    toml = toml_without_files(fixture) + "\n[files]\n"
    for role in ROLES:
        pts = read_csv(fixture / f"{role}.csv")
        name = f"{role}.{ext}"
        writer(directory / name, pts)
        toml += f'{role} = {{ path = "{name}"{extra} }}\n'
    (directory / "measurement.toml").write_text(toml)


def ply_writer(text, dtype):
    def write(path, pts):
        v = np.array([tuple(p) for p in pts], dtype=[("x", dtype), ("y", dtype), ("z", dtype)])
        plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], text=text).write(str(path))

    return write


def e57_writer(path, pts):
    """Metres; the second half of the points in a scan rotated 90 degrees
    about z and moved 2 m in x (p = R p_local + t, pye57's convention)."""
    m = pts / 1000.0
    half = len(m) // 2
    e = pye57.E57(str(path), mode="w")
    first = m[:half]
    e.write_scan_raw(
        {"cartesianX": first[:, 0].copy(), "cartesianY": first[:, 1].copy(), "cartesianZ": first[:, 2].copy()},
        name="scan 1",
    )
    second = m[half:]
    # local = R^-1 (p - t), R = 90 degrees about z: R^-1 (x, y) = (y, -x).
    lx, ly, lz = second[:, 1], -(second[:, 0] - 2.0), second[:, 2]
    c = math.sqrt(0.5)
    e.write_scan_raw(
        {"cartesianX": lx.copy(), "cartesianY": ly.copy(), "cartesianZ": lz.copy()},
        name="scan 2",
        rotation=np.array([c, 0.0, 0.0, c]),
        translation=np.array([2.0, 0.0, 0.0]),
    )
    e.close()


def calibrate(binary, directory, logs):
    out = subprocess.run(
        [binary, "calibrate", str(directory), "--json", "--audit-dir", str(logs)],
        capture_output=True,
        text=True,
    )
    if out.returncode != 0:
        sys.exit(f"{directory.name}: toolcal calibrate exited {out.returncode}: {out.stderr}")
    return json.loads(out.stdout)["tframe"]


def difference(a, b):
    dp = math.dist(a["trans"], b["trans"])
    dot = abs(sum(x * y for x, y in zip(a["rot"], b["rot"])))
    return dp, math.degrees(2.0 * math.acos(min(1.0, dot)))


def main():
    binary, fixture, scratch = sys.argv[1], pathlib.Path(sys.argv[2]), pathlib.Path(sys.argv[3])
    logs = scratch / "logs"
    base = calibrate(binary, fixture, logs)
    cases = [
        ("ply ascii (plyfile)", "ply", ply_writer(True, "f8"), 0.002, 0.0002),
        ("ply binary double (plyfile)", "ply", ply_writer(False, "f8"), 0.002, 0.0002),
        ("ply binary float32 (plyfile)", "ply", ply_writer(False, "f4"), 0.005, 0.0005),
        ("e57, two scans with a pose (pye57)", "e57", e57_writer, 0.002, 0.0002),
    ]
    failed = False
    for k, (name, ext, writer, tol_mm, tol_deg) in enumerate(cases):
        directory = scratch / f"set{k}"
        write_set(directory, fixture, ext, writer)
        dp, da = difference(base, calibrate(binary, directory, logs))
        ok = dp <= tol_mm and da <= tol_deg
        failed |= not ok
        print(f"{'ok  ' if ok else 'FAIL'} {name:<40} {dp:.2e} mm {da:.2e} deg (limit {tol_mm} mm, {tol_deg} deg)")
    if failed:
        sys.exit("a format's tframe differs from the CSV set's")


if __name__ == "__main__":
    main()

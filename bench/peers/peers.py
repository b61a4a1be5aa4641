"""Peers side by side: the same data sets for every library, one run.

Called by run.sh (which makes the virtual environment and builds toolcal).
Data: fitting.md §3 (r 17.44 mm, L 150 mm, 549 barrel points; R 63 mm,
58 flange points; σ 0.1 mm; about 2 m from the camera at the origin).
Accuracy: RMS over trials of the error against the truth, divided by the
closed-form Cramér-Rao bound of fitting.md §1.4 / §2.7 (computed here,
independently of toolcal). Time: median wall time per fit, in-process for
everyone (toolcal: `toolcal fit --repeat N --json` on each data set,
parsing excluded), every method on the same data sets, interleaved in
blocks (see `run`).
"""

import argparse
import csv
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from importlib import metadata

import numpy as np

SIGMA = 0.1


# --- data -------------------------------------------------------------------

def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def basis(axis, at, facing=None):
    """(a, b) ⊥ axis, a towards the camera at the origin (the arc's middle)."""
    f = -np.asarray(at, float) if facing is None else np.asarray(facing, float)
    a = f - axis * axis.dot(f)
    if np.linalg.norm(a) < 1e-9:
        a = np.cross(axis, [1.0, 0.0, 0.0])
    a = unit(a)
    return a, np.cross(axis, a)


def cylinder_points(rng, mid, axis, r, length, n, span):
    a, b = basis(axis, mid)
    t = length * (rng.random(n) - 0.5)
    phi = span * (rng.random(n) - 0.5)
    p = mid + np.outer(t, axis) + r * (np.outer(np.cos(phi), a) + np.outer(np.sin(phi), b))
    return p + rng.normal(0.0, SIGMA, p.shape)


def circle_points(rng, centre, normal, radius, n, span):
    a, b = basis(normal, centre)
    phi = span * (rng.random(n) - 0.5)
    p = centre + radius * (np.outer(np.cos(phi), a) + np.outer(np.sin(phi), b))
    return p + rng.normal(0.0, SIGMA, p.shape)


def arc_moments(span):
    a = span / 2.0
    c1 = math.sin(a) / a
    c2 = 0.5 + math.sin(2 * a) / (4 * a)
    s2 = 0.5 - math.sin(2 * a) / (4 * a)
    return c1, c2, s2, c2 - c1 * c1


def cylinder_crlb(n, length, span):
    """fitting.md §2.7: (position at mid-length, angle rad, radius)."""
    _, c2, s2, d = arc_moments(span)
    v = SIGMA ** 2 / n
    return (math.sqrt(v / d + v / s2), math.sqrt(12 * v / length ** 2 * (1 / c2 + 1 / s2)), math.sqrt(v * c2 / d))


def circle_crlb(n, radius, span):
    """fitting.md §1.4: (centre 3-D, normal rad, radius)."""
    _, c2, s2, d = arc_moments(span)
    v = SIGMA ** 2 / n
    in_plane = v / d + v / s2
    return (math.sqrt(in_plane + v * c2 / d), math.sqrt(v / radius ** 2 * (1 / d + 1 / s2)), math.sqrt(v * c2 / d))


def elevation(az, el):
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


CYL_MID = np.array([420.0, -310.0, 1930.0])
CYLINDERS = [
    ("general axis, full", elevation(0.6, math.radians(40)), 360),
    ("axis 1° from XY, full", elevation(0.6, math.radians(1)), 360),
    ("general axis, 180° facing", elevation(0.6, math.radians(40)), 180),
    ("general axis, 90° facing", elevation(0.6, math.radians(40)), 90),
]
CIRCLE_CENTRE = np.array([250.0, -150.0, 1776.0])
CIRCLE_NORMAL = unit([0.0, math.sin(math.radians(20)), -math.cos(math.radians(20))])
CIRCLES = [("full circle", 360), ("180° arc", 180), ("90° arc", 90)]


# --- peers ------------------------------------------------------------------

def plane_frame(p):
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c)
    return c, vt[0], vt[1], vt[2]


def circle_2d_then_3d(fit2d):
    def run(p):
        c, u, v, n = plane_frame(p)
        q = p - c
        x, y = q @ u, q @ v
        xc, yc, r = fit2d(x, y)
        return c + xc * u + yc * v, n, r
    return run


def circle_fit_peer(name):
    import circle_fit
    f = getattr(circle_fit, name)

    def fit2d(x, y):
        xc, yc, r, _ = f(np.column_stack([x, y]))
        return xc, yc, r
    return circle_2d_then_3d(fit2d)


def skspatial_circle(p):
    from skspatial.objects import Circle
    c, u, v, n = plane_frame(p)
    q = p - c
    # Circle.best_fit is 2-D: it is given the in-plane coordinates.
    circ = Circle.best_fit(np.column_stack([q @ u, q @ v]))
    return c + circ.point[0] * u + circ.point[1] * v, n, circ.radius


def scipy_circle(p):
    from scipy.optimize import least_squares
    c, u, v, n = plane_frame(p)
    q = p - c
    x, y = q @ u, q @ v

    def res(g):
        return np.hypot(x - g[0], y - g[1]) - g[2]
    # Started off the centroid by 1e-3 (fitting.md §4: at exactly 0 MINPACK's step is noise).
    g = least_squares(res, [1e-3, 1e-3, np.hypot(x, y).mean()], method="lm").x
    return c + g[0] * u + g[1] * v, n, g[2]


def ransac_circle(p):
    import pyransac3d as pyrsc
    centre, axis, radius, _ = pyrsc.Circle().fit(p, thresh=0.3, maxIteration=1000)
    return np.asarray(centre), unit(axis), radius


def cylinder_fitting_peer(p):
    from cylinder_fitting import fit
    w, c, r, _ = fit(p)
    return np.asarray(c), unit(w), r


def skspatial_cylinder(p):
    from skspatial.objects import Cylinder
    c = Cylinder.best_fit(p)
    return np.asarray(c.point), unit(c.vector), c.radius


def ransac_cylinder(iterations):
    def run(p):
        import pyransac3d as pyrsc
        centre, axis, radius, _ = pyrsc.Cylinder().fit(p, thresh=0.3, maxIteration=iterations)
        return np.asarray(centre), unit(axis), radius
    return run


def scipy_cylinder(p):
    """Generic baseline: geometric least squares from the PCA line."""
    from scipy.optimize import least_squares
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c)
    w0, e1, e2 = vt[0], vt[1], vt[2]

    def line(g):
        w = unit(w0 + g[0] * e1 + g[1] * e2)
        return c + g[2] * e1 + g[3] * e2, w

    def res(g):
        q, w = line(g)
        d = p - q
        return np.linalg.norm(d - np.outer(d @ w, w), axis=1) - g[4]
    d0 = p - c
    r0 = np.linalg.norm(d0 - np.outer(d0 @ w0, w0), axis=1).mean()
    g = least_squares(res, [0.0, 0.0, 0.0, 0.0, r0], method="lm").x
    q, w = line(g)
    return q, w, g[4]


def numpy_lm_cylinder(p, iterations=100):
    """A plain Levenberg-Marquardt in numpy, as one would write it: the
    geometric residual and its analytic Jacobian (fitting.md §2.5: tilts and
    shifts of the axis in a basis perpendicular to it, and the radius), a
    PCA axis and an algebraic (Kasa) cross-section to start, Marquardt
    damping. The same algorithm as toolcal's LM, vectorised in numpy."""
    c = p.mean(axis=0)
    x = p - c
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    w = vt[0]

    def perp(w):
        t = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = unit(t - w * (t @ w))
        return u, np.cross(w, u)

    u, v = perp(w)
    pu, pv = x @ u, x @ v
    sol = np.linalg.lstsq(np.c_[pu, pv, np.ones_like(pu)], pu * pu + pv * pv, rcond=None)[0]
    cu, cv = sol[0] / 2, sol[1] / 2
    r = math.sqrt(sol[2] + cu * cu + cv * cv)
    q = cu * u + cv * v

    def resjac(q, w, r):
        u, v = perp(w)
        d = x - q
        s, du, dv = d @ w, d @ u, d @ v
        rho = np.sqrt(du * du + dv * dv)
        a, b = du / rho, dv / rho
        return rho - r, np.c_[-s * a, -s * b, -a, -b, -np.ones_like(a)], u, v

    res, jac, u, v = resjac(q, w, r)
    cost, lam = res @ res, 1e-3
    for _ in range(iterations):
        h, g = jac.T @ jac, jac.T @ res
        step = -np.linalg.solve(h + lam * np.diag(np.diag(h)), g)
        w2 = unit(w + u * step[0] + v * step[1])
        q2 = q + u * step[2] + v * step[3]
        q2 = q2 - w2 * (q2 @ w2)
        r2 = r + step[4]
        res2, jac2, u2, v2 = resjac(q2, w2, r2)
        c2 = res2 @ res2
        if c2 <= cost:
            done = cost - c2 <= 1e-14 * c2 or np.max(np.abs(step)) < 1e-12
            q, w, r, res, jac, u, v, cost = q2, w2, r2, res2, jac2, u2, v2, c2
            lam = max(lam / 3, 1e-12)
            if done:
                break
        else:
            lam *= 4
    return c + q, w, r


# --- errors -----------------------------------------------------------------

def line_angle(a, b):
    return math.acos(min(1.0, abs(float(unit(a) @ unit(b)))))


def cylinder_errors(fit, mid, axis, r):
    q, w, rr = fit
    d = mid - q
    off = np.linalg.norm(d - w * (d @ w))
    return off, line_angle(w, axis), rr - r


def circle_errors(fit, centre, normal, radius):
    c, n, r = fit
    return np.linalg.norm(c - centre), line_angle(n, normal), r - radius


def rms(v):
    return math.sqrt(sum(x * x for x in v) / len(v)) if v else float("nan")


# Fits timed in-process per data set (after toolcal's own 50 ms warm-up).
TOOLCAL_REPEAT = 20
# The fast peers (100 sets or more), likewise: one untimed call on the set,
# then the median of these; the slow ones are timed once per set.
PEER_REPEAT = 5
# Data sets a method fits in a row before the next method takes them.
BLOCK = 25


def toolcal_fit(exe, shape, path, repeat):
    out = subprocess.run([exe, "fit", shape, path, "--json", "--repeat", str(repeat)],
                         capture_output=True, text=True, check=False)
    if out.returncode != 0:
        return None, None
    v = json.loads(out.stdout)
    t = v["timing"]["median_us"] * 1e-6
    if shape == "cylinder":
        return (np.array(v["axis_point"]), unit(v["axis_direction"]), v["radius"]), t
    return (np.array(v["center"]), unit(v["normal"]), v["radius"]), t


def timed(fn, p, repeat):
    """A peer's fit of one data set: with `repeat` > 1, one untimed call and
    then the median of `repeat` timed ones, as toolcal is timed on each set
    (warm-up, then the median of its repeats); with 1, one timed call."""
    times = []
    try:
        if repeat > 1:
            fn(p)
        for _ in range(repeat):
            t = time.perf_counter()
            r = fn(p)
            times.append(time.perf_counter() - t)
    except Exception as e:  # a peer that raises is a failed fit, reported as such
        return None, None, f"{type(e).__name__}"
    return r, statistics.median(times), None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--toolcal", required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=2015)
    ap.add_argument("--out", default=None, help="also write the table here (Markdown)")
    ap.add_argument("--update", default=None,
                    help="replace the text between <!-- peers:begin --> and <!-- peers:end --> in this file")
    a = ap.parse_args()
    q = a.quick
    fast = 40 if q else 200
    work = tempfile.mkdtemp(prefix="toolcal-peers-")
    cyl_methods = [
        ("toolcal LM (Rust, in-process)", "toolcal", fast),
        ("numpy LM, the same algorithm vectorised", numpy_lm_cylinder, fast),
        ("scipy least_squares, geometric (baseline)", scipy_cylinder, 20 if q else 100),
        ("scikit-spatial Cylinder.best_fit", skspatial_cylinder, 3 if q else 15),
        ("cylinder_fitting.fit", cylinder_fitting_peer, 2 if q else 6),
        ("pyransac3d Cylinder, 1000 it", ransac_cylinder(1000), 2 if q else 8),
    ]
    circ_methods = [
        ("toolcal Hyper (Rust, in-process)", "toolcal", fast),
        ("circle-fit hyperLSQ", circle_fit_peer("hyperLSQ"), fast),
        ("circle-fit taubinSVD", circle_fit_peer("taubinSVD"), fast),
        ("circle-fit standardLSQ", circle_fit_peer("standardLSQ"), fast),
        ("scikit-spatial Circle.best_fit (2-D)", skspatial_circle, fast),
        ("scipy least_squares, geometric (baseline)", scipy_circle, fast),
        ("pyransac3d Circle, 1000 it", ransac_circle, 5 if q else 20),
    ]
    rows = []
    total_start = time.perf_counter()

    def run(shape, label, truth, gen, methods, crlb, errors):
        trials = max(m[2] for m in methods)
        rng = np.random.default_rng([a.seed, len(rows)])
        sets = [gen(rng) for _ in range(trials)]
        paths = []
        for k, p in enumerate(sets):
            path = os.path.join(work, f"{shape}-{len(rows)}-{k}.csv")
            with open(path, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["x", "y", "z"])
                w.writerows(p.tolist())
            paths.append(path)
        # Interleaved by blocks of data sets: each method fits a block in a
        # row (warm, as a caller fitting many sets would see it; one set at
        # a time left the peers' caches cold and made hyperLSQ 6× slower),
        # then the next method the same block, so a drift of the VM's speed
        # (30% within an hour here) falls on every method alike.
        errs = [[] for _ in methods]
        times = [[] for _ in methods]
        failed = [{} for _ in methods]
        for block in range(0, trials, BLOCK):
            for m, (name, fn, n) in enumerate(methods):
                for k in range(block, min(block + BLOCK, n)):
                    if fn == "toolcal":
                        # Timed on every data set, as the fast peers are: the
                        # median over the sets of each set's median.
                        fit, t = toolcal_fit(a.toolcal, shape, paths[k], TOOLCAL_REPEAT)
                        if t is not None:
                            times[m].append(t)
                        err = "refused" if fit is None else None
                    else:
                        fit, t, err = timed(fn, sets[k], PEER_REPEAT if n >= 100 else 1)
                        if t is not None:
                            times[m].append(t)
                    if fit is None:
                        failed[m][err or "failed"] = failed[m].get(err or "failed", 0) + 1
                        continue
                    errs[m].append(errors(fit, *truth))
        tool_time = None
        for m, (name, fn, n) in enumerate(methods):
            med = statistics.median(times[m]) if times[m] else float("nan")
            if fn == "toolcal":
                tool_time = med
            ratio = [rms([e[i] for e in errs[m]]) / crlb[i] for i in range(3)]
            rows.append((shape, label, name, n, ratio, med, med / tool_time if tool_time else float("nan"),
                         failed[m]))
            print(f"{shape:8} {label:28} {name:44} n={n:3} pos/ang/r = "
                  f"{ratio[0]:.2f}/{ratio[1]:.2f}/{ratio[2]:.2f} × CRLB, {med * 1e3:.3f} ms", file=sys.stderr)

    for label, axis, arc in CYLINDERS:
        span = math.radians(arc)
        run("cylinder", label, (CYL_MID, axis, 17.44),
            lambda rng, axis=axis, span=span: cylinder_points(rng, CYL_MID, axis, 17.44, 150.0, 549, span),
            cyl_methods, cylinder_crlb(549, 150.0, span), cylinder_errors)
    for label, arc in CIRCLES:
        span = math.radians(arc)
        run("circle", label, (CIRCLE_CENTRE, CIRCLE_NORMAL, 63.0),
            lambda rng, span=span: circle_points(rng, CIRCLE_CENTRE, CIRCLE_NORMAL, 63.0, 58, span),
            circ_methods, circle_crlb(58, 63.0, span), circle_errors)

    versions = ", ".join(f"{p} {metadata.version(p)}" for p in
                         ["numpy", "scipy", "circle-fit", "cylinder-fitting", "pyransac3d", "scikit-spatial"])
    tool_version = subprocess.run([a.toolcal, "--version"], capture_output=True, text=True).stdout.strip()
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    out = [
        f"Measured by `bench/peers/run.sh{' --quick' if q else ''}` on {time.strftime('%Y-%m-%d')}: "
        f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, Python {platform.python_version()} "
        f"({versions}); {tool_version}. One BLAS thread. {time.perf_counter() - total_start:.0f} s in all.",
        "",
        "Accuracy is RMS over the trials divided by the Cramér-Rao bound (1.00 = as good as any unbiased "
        "estimator can be); time is the median wall time of one fit in-process; × = time / toolcal's.",
        "",
    ]
    for shape, cols in [("cylinder", ("axis position", "axis angle", "radius")),
                        ("circle", ("centre (3-D)", "normal", "radius"))]:
        out.append(f"| {shape} data set | method | trials | {cols[0]} | {cols[1]} | {cols[2]} | time per fit | × |")
        out.append("|---|---|---|---|---|---|---|---|")
        for s, label, name, n, ratio, med, rel, failed in rows:
            if s != shape:
                continue
            fail = "" if not failed else " (" + ", ".join(f"{v} {k}" for k, v in failed.items()) + ")"
            t = (f"{med * 1e6:.1f} µs" if med < 1e-5 else f"{med * 1e6:.0f} µs" if med < 1e-3
                 else f"{med * 1e3:.1f} ms" if med < 1 else f"{med:.2f} s")
            # One decimal where it decides a 15× goal.
            x = f"{rel:.1f}" if rel < 100 else f"{rel:.0f}"
            out.append(f"| {label} | {name}{fail} | {n} | {ratio[0]:.2f} | {ratio[1]:.2f} | {ratio[2]:.2f} | {t} | {x} |")
        out.append("")
    text = "\n".join(out)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    if a.update:
        with open(a.update) as f:
            doc = f.read()
        begin, end = "<!-- peers:begin -->", "<!-- peers:end -->"
        i, j = doc.find(begin), doc.find(end)
        if i < 0 or j < i:
            sys.exit(f"{a.update}: no {begin} … {end} block to replace")
        with open(a.update, "w") as f:
            f.write(doc[: i + len(begin)] + "\n" + text + "\n" + doc[j:])


if __name__ == "__main__":
    main()

"""Random vessel trees of the default phantom's kind, for :meth:`casog.sim.phantom.Phantom.generate`.

An inlet on the bottom edge, 3-5 bifurcations on the way to the target (the last one a triple), side
branches that end blind or run out of the model; a layout is rejected when distinct vessels touch,
the tree cannot be built or fewer than three bifurcations lie on the correct path.

The triple bifurcation is laid out as the default phantom's (``Phantom.default``, the paper's Fig. 1):
the target branch turns 34–46° to one side, straight on is a short dead end, and the third branch turns
46–57° to the other side. (Until 2026-12-22 the target branch went straight on between two side
branches; the scripted volunteers, who line the bend up with the branch they want, then delivered only
about half of the time: a bend lined up with the straight branch is the one the camera foreshortens
most.)
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from casog.sim.errors import PhantomError

if TYPE_CHECKING:
    from casog.sim.phantom import Phantom


def random_tree(cls: type[Phantom], rng: np.random.Generator, pid: str, size: int) -> Phantom | None:
    """One attempt at a random ``size`` x ``size`` tree built with ``cls.from_polylines``; ``None`` when
    vessels collide or the layout is degenerate."""
    x0 = float(rng.uniform(40, 100))
    main_r, side_r, small_r = 2.4, 2.0, 1.6
    heading = -math.pi / 2 + rng.uniform(-0.2, 0.2)
    p = (x0, size - 0.5)
    polylines: list[tuple[list[tuple[float, float]], float]] = []
    n_bif = int(rng.integers(3, 6))
    seg_len = rng.uniform(18, 30, size=n_bif + 1)
    seg_len[-1] = rng.uniform(16, 26)
    radius = main_r
    side_c = 1
    for k in range(n_bif + 1):
        turn = rng.uniform(-0.5, 0.5) if k < n_bif else side_c * rng.uniform(0.0, 0.3)
        mid_h = heading + turn / 2
        mid = (p[0] + math.cos(mid_h) * seg_len[k] / 2, p[1] + math.sin(mid_h) * seg_len[k] / 2)
        heading = heading + turn
        q = (mid[0] + math.cos(heading) * seg_len[k] / 2, mid[1] + math.sin(heading) * seg_len[k] / 2)
        if not (8 <= q[0] <= size - 8 and 8 <= q[1] <= size - 8):
            return None
        polylines.append(([p, mid, q], radius))
        if k == n_bif:
            target = q
            break
        triple = k == n_bif - 1
        if triple:  # the target branch turns to side_c; straight on a dead end; the other side turns more
            side_c = int(rng.choice([-1, 1]))
            branches = [(rng.uniform(-0.1, 0.1), False), (-side_c * rng.uniform(0.8, 1.0), rng.random() < 0.5)]
        else:
            branches = [(int(rng.choice([-1, 1])) * rng.uniform(0.6, 1.0), rng.random() < 0.5)]
        for offset, to_edge in branches:
            ang = heading + offset
            pts = [q]
            h2, cur = ang, q
            length = rng.uniform(15, 30) if not to_edge else 400
            walked = 0.0
            while walked < length:
                h2 += rng.uniform(-0.15, 0.15)
                nxt = (cur[0] + 6 * math.cos(h2), cur[1] + 6 * math.sin(h2))
                walked += 6
                if not (-0.5 <= nxt[0] <= size - 0.5 and -0.5 <= nxt[1] <= size - 0.5):
                    nxt = (min(max(nxt[0], -0.5), size - 0.5), min(max(nxt[1], -0.5), size - 0.5))
                    pts.append(nxt)
                    break
                pts.append(nxt)
                cur = nxt
            polylines.append((pts, small_r if triple else side_r))
        if triple:  # the correct continuation of the triple bifurcation turns to side_c, as the default's
            heading += side_c * rng.uniform(0.6, 0.8)
        radius = side_r if k >= 1 else main_r
        if k == n_bif - 1:
            radius = small_r
        p = q
    ph = cls.from_polylines(pid, polylines, outset=(x0, size - 0.5), target=target)
    # reject layouts where distinct vessels touch: each vessel pixel must be near one polyline only
    count = np.zeros(ph.shape, dtype=np.int32)
    for pts, r in polylines:
        part = cls.from_polylines("tmp", [(pts, r + 1.5)], pts[0], pts[-1])
        count += part.vessel_mask
    junction_px = np.zeros(ph.shape, dtype=bool)
    yy, xx = np.mgrid[: ph.shape[0], : ph.shape[1]]
    for pts, _ in polylines:
        junction_px |= (xx - pts[0][0]) ** 2 + (yy - pts[0][1]) ** 2 <= 12**2
    if (count[~junction_px] > 1).any():
        return None
    try:
        ph.tree  # noqa: B018 - builds and validates the tree
    except PhantomError:
        return None
    if len(ph.bifurcations_on_path()) < 3:
        return None
    return ph

"""Procedural road network for the synthetic NAVSIM-format world (numpy only).

The world is a grid of ``nx x ny`` signalised 4-way intersections (centres ``spacing`` metres apart),
joined by two-way roads with ``LANES_PER_DIR`` lanes per direction. Roads between intersections are
straight or curved (a lateral bump ``A sin^4``, A in {3, 5} m, over the middle 80 % of the road, flat near the
intersections; curved roads have a painted median, each direction's lanes ``MEDIAN_HALF`` = 0.6 m off
the centre line at the middle of the road, tapering to 0 with the bump; the roadblocks reach the centre
line, the lanes do not); intersections on the grid border get straight dead-end stub roads so every
intersection has four arms. Right-hand traffic (US), lane index 0 = leftmost (next to the median).

Geometry (all in metres, a local frame; ``WorldMap.origin`` is added when writing the GeoPackage):
- lane width ``LANE_W`` = 3.7 plus a 1.5 m paved shoulder (inside the roadblock polygon) right of
  the rightmost lane; an intersection is an octagon of half size ``INT_H`` = 18 whose chamfered
  corners leave the arms exactly as wide as the road at the boundary;
- per arm (nuPlan layout): a traffic-light stop polygon over the incoming lanes at arm distance
  [18, 19.5] (the lanes end at the stop line, 18 m, where the lane connectors start; vehicles stop
  with their front bumper about 1 m before it, as PDM-Closed does before a red connector), and a
  crosswalk just inside the intersection, over arm distance [13.5, 17.5], whose ends lie on the
  corner walkways;
- lane connectors per incoming arm: straight (lane k -> lane k), left (lane 0 -> lane 0), right
  (lane 1 -> lane 1), quintic Bezier curves tangent to both lanes with zero end curvature;
- walkways (3 m wide, 0.5 m from the kerb) along every road and around the intersection corners,
  mid-block crosswalks on some straight roads, carparks with parked cars and buildings in the blocks.

Traffic lights: two phases per intersection - NS arms, then EW arms - each followed by yellow and
all-red; left turns are permissive (left-turners yield to oncoming traffic). ``WorldMap.light_state(connector, t)`` gives
0 green / 1 yellow / 2 red (nuPlan's TrafficLightStatusType values; NAVSIM's ``is_red`` = 2).

Ids are GeoPackage fids, unique over the map (ranges: lanes 100000+, connectors 200000+, lane groups
300000+, lane-group connectors 400000+, intersections 500000+, boundaries 600000+, baseline paths
700000+, stop polygons 800000+, crosswalks 810000+, walkways 820000+, carparks 830000+, road
segments 840000+, generic drivable areas 850000+, traffic lights 860000+, dubins nodes 870000+).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import numpy as np

from resad_jax import geometry as geo

LANE_W = 3.7
LANES_PER_DIR = 2
INT_H = 18.0  # intersection half size
CROSSWALK_D = 4.0  # crosswalk depth along the arm
STOP_D = 1.5  # stop polygon depth
WALK_GAP = 0.5
WALK_W = 3.0
STUB_LEN = 70.0
LANE_HALF = LANES_PER_DIR * LANE_W  # lanes of one direction
SHOULDER = 1.5  # paved shoulder right of the rightmost lane (part of the roadblock)
ROAD_HALF = LANE_HALF + SHOULDER  # kerb offset from the median
# nuPlan layout at a signalised arm: the lane ends at the stop line (the stop polygon is the last
# STOP_D of the lane), the lane connectors start there and the crosswalk lies just inside the
# intersection, over the connectors (PDM-Closed stops 1 m before a red connector, so does the expert)
CROSSWALK_IN = 0.5  # gap between the crosswalk and the connector start
STOP_LINE_DIST = INT_H + STOP_D  # arm distance of the stop polygon's far edge

# Light phases (axis of the incoming arms); lefts are permissive (yield to oncoming traffic).
PHASES = ("NS", "EW")
YELLOW_S = 2.5
# Painted median half width at the middle of a curved road (see `_add_edge`).
MEDIAN_HALF = 0.6
ALL_RED_S = 1.5

DIRS = {"E": (1.0, 0.0), "N": (0.0, 1.0), "W": (-1.0, 0.0), "S": (0.0, -1.0)}
OPPOSITE = {"E": "W", "W": "E", "N": "S", "S": "N"}
LEFT_OF = {"E": "N", "N": "W", "W": "S", "S": "E"}  # heading rotated +90 deg
RIGHT_OF = {v: k for k, v in LEFT_OF.items()}

TURN_STRAIGHT, TURN_LEFT, TURN_RIGHT = 0, 1, 2


# ---------------------------------------------------------------------------------------------
# Polylines
# ---------------------------------------------------------------------------------------------


def polyline_tangents(xy: np.ndarray) -> np.ndarray:
    """Unit tangents [N, 2] of a polyline [N, 2] (central differences, one-sided at the ends)."""
    d = np.gradient(xy, axis=0)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(n, 1e-12)


def offset_polyline(xy: np.ndarray, d) -> np.ndarray:
    """Shift a polyline by ``d`` metres along its left normal (negative = right)."""
    t = polyline_tangents(xy)
    nrm = np.stack([-t[:, 1], t[:, 0]], axis=1)
    return xy + nrm * np.asarray(d, dtype=np.float64)[..., None]


def resample(xy: np.ndarray, step: float = 0.5) -> np.ndarray:
    """Resample a polyline at (about) ``step`` metres, keeping both end points."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(math.ceil(s[-1] / step)), 1)
    q = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], axis=1)


class Path:
    """A polyline with arc length: ``xy`` [N, 2], ``s`` [N] (cumulative metres), ``heading`` [N]."""

    def __init__(self, xy: np.ndarray):
        xy = np.asarray(xy, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        self.xy = xy[keep]
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        t = polyline_tangents(self.xy)
        self.heading = np.arctan2(t[:, 1], t[:, 0])
        self._hu = np.unwrap(self.heading)
        self._cos, self._sin = np.cos(self.heading), np.sin(self.heading)
        self.length = float(self.s[-1])
        # curvature from heading change per arc length
        dh = np.angle(np.exp(1j * np.gradient(np.unwrap(self.heading))))
        ds = np.gradient(self.s)
        self.curvature = dh / np.maximum(ds, 1e-6)

    def interp(self, s):
        """Position [.., 2] and heading [..] at arc length ``s`` (clamped to the path)."""
        if np.ndim(s) == 0:
            s = min(max(float(s), 0.0), self.length)
            x = np.interp(s, self.s, self.xy[:, 0])
            y = np.interp(s, self.s, self.xy[:, 1])
            h = float(np.interp(s, self.s, self._hu))
            return np.array([x, y]), math.remainder(h, 2 * math.pi)
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, self._hu)
        return np.stack([x, y], axis=-1), np.angle(np.exp(1j * h))

    def curvature_at(self, s):
        return np.interp(np.clip(s, 0.0, self.length), self.s, self.curvature)

    def project(self, pts: np.ndarray, s_lo: float = -np.inf, s_hi: float = np.inf):
        """Project points [M, 2] onto the path between arc lengths [s_lo, s_hi].

        Returns (s [M], lateral [M] (left positive), index of the nearest vertex). Uses the nearest
        vertex and its tangent (vertices are <= 1 m apart)."""
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        n = len(self.s)
        i0 = int(self.s.searchsorted(s_lo)) if s_lo > -1e300 else 0
        i1 = int(self.s.searchsorted(s_hi, side="right")) if s_hi < 1e300 else n
        i0 = min(max(i0 - 1, 0), n - 1)
        i1 = max(min(i1 + 1, n), i0 + 1)
        seg = self.xy[i0:i1]
        dx = pts[:, 0:1] - seg[None, :, 0]
        dy = pts[:, 1:2] - seg[None, :, 1]
        k = (dx * dx + dy * dy).argmin(axis=1) + i0
        rel = pts - self.xy[k]
        c, sn = self._cos[k], self._sin[k]
        lon = rel[:, 0] * c + rel[:, 1] * sn
        lat = -rel[:, 0] * sn + rel[:, 1] * c
        return self.s[k] + lon, lat, k


def bezier(p0, h0, p3, h3, n: int = 40) -> np.ndarray:
    """Quintic Bezier from p0 (heading h0) to p3 (heading h3) with zero curvature at both ends.

    Control points p0, p0 + 0.3 r0 d0, p0 + 0.7 r0 d0, p3 - 0.7 r3 d3, p3 - 0.3 r3 d3, p3 where
    r0 = |C - p0|, r3 = |p3 - C| and C is the intersection of the two tangent lines (peak curvature
    about 1.45 / R for a quarter turn of radius R); near-parallel headings use r = |p3 - p0| / 2."""
    p0 = np.asarray(p0, float)
    p3 = np.asarray(p3, float)
    d0 = np.array([math.cos(h0), math.sin(h0)])
    d3 = np.array([math.cos(h3), math.sin(h3)])
    den = d0[0] * (-d3[1]) - d0[1] * (-d3[0])
    if abs(den) < 1e-6:
        r0 = r3 = np.linalg.norm(p3 - p0) / 2
    else:
        rhs = p3 - p0
        a = (rhs[0] * (-d3[1]) - rhs[1] * (-d3[0])) / den
        C = p0 + a * d0
        r0 = np.linalg.norm(C - p0)
        r3 = np.linalg.norm(p3 - C)
    P = [p0, p0 + 0.3 * r0 * d0, p0 + 0.7 * r0 * d0, p3 - 0.7 * r3 * d3, p3 - 0.3 * r3 * d3, p3]
    t = np.linspace(0.0, 1.0, n)[:, None]
    coef = [1, 5, 10, 10, 5, 1]
    out = np.zeros((n, 2))
    for i, Pi in enumerate(P):
        out += coef[i] * (t ** i) * ((1 - t) ** (5 - i)) * Pi[None]
    return out


def simplify(xy: np.ndarray, tol: float = 0.03) -> np.ndarray:
    """Ramer-Douglas-Peucker simplification of an open polyline (end points kept)."""
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) <= 2:
        return xy
    keep = np.zeros(len(xy), bool)
    keep[0] = keep[-1] = True
    stack = [(0, len(xy) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, b = xy[i], xy[j]
        d = b - a
        n = math.hypot(d[0], d[1])
        seg = xy[i + 1: j]
        if n < 1e-12:
            dist = np.linalg.norm(seg - a, axis=1)
        else:
            dist = np.abs(d[0] * (seg[:, 1] - a[1]) - d[1] * (seg[:, 0] - a[0])) / n
        k = int(np.argmax(dist))
        if dist[k] > tol:
            m = i + 1 + k
            keep[m] = True
            stack += [(i, m), (m, j)]
    return xy[keep]


MAX_POLY_VERTICES = 60  # the PDM scorer pads polygons to 64 vertices (scoring.max_polygon_vertices)


def band_polygon(center_xy: np.ndarray, d_left: float, d_right: float) -> np.ndarray:
    """Polygon [V, 2] (counter-clockwise, open ring) between two offsets of a polyline, each side
    simplified (RDP, 3 cm, coarser if needed) to at most MAX_POLY_VERTICES vertices in all."""
    left = offset_polyline(center_xy, d_left)
    right = offset_polyline(center_xy, d_right)
    return side_polygon(right, left)


def side_polygon(right: np.ndarray, left: np.ndarray) -> np.ndarray:
    """Ring from a right boundary (travel order) and a left boundary (travel order), simplified."""
    tol = 0.03
    while True:
        r, l = simplify(right, tol), simplify(left, tol)
        if len(r) + len(l) <= MAX_POLY_VERTICES:
            return np.concatenate([r, l[::-1]], axis=0)
        tol *= 1.6


def rect_polygon(cx, cy, heading, length, width) -> np.ndarray:
    """`[4, 2]` corners FL, RL, RR, FR of an oriented rectangle (`geometry.box_corners`)."""
    return geo.box_corners(np.array([cx, cy, heading, length, width], dtype=np.float64), xp=np)


# ---------------------------------------------------------------------------------------------
# Map objects
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Lane:
    id: int
    group: int
    index: int
    path: Path
    left: np.ndarray  # left boundary polyline
    right: np.ndarray
    polygon: np.ndarray
    speed_limit: float
    edge: int
    successors: list = dataclasses.field(default_factory=list)  # connector ids
    predecessors: list = dataclasses.field(default_factory=list)
    left_boundary: int = 0
    right_boundary: int = 0
    stub_out: bool = False  # leads to a dead end (stub away from the grid)
    stub_in: bool = False  # comes from a dead end


@dataclasses.dataclass
class Connector:
    id: int
    exit_lane: int
    entry_lane: int
    group_connector: int
    intersection: int
    speed_limit: float
    stop_line: int
    turn: int
    path: Path
    polygon: np.ndarray
    left: np.ndarray
    right: np.ndarray
    axis: str  # "NS" / "EW" (axis of the incoming arm)
    left_boundary: int = 0
    right_boundary: int = 0


@dataclasses.dataclass
class LaneGroup:
    id: int
    lanes: list
    polygon: np.ndarray
    edge: int
    forward: bool
    left_boundary: int = 0
    right_boundary: int = 0
    from_int: Optional[int] = None  # intersection at its start (None for inbound stubs)
    to_int: Optional[int] = None  # intersection at its end (None for outbound stubs)
    to_arm: Optional[str] = None  # arm side at to_int
    from_arm: Optional[str] = None


@dataclasses.dataclass
class GroupConnector:
    id: int
    from_group: int
    to_group: int
    intersection: int
    connectors: list
    polygon: np.ndarray
    left_boundary: int = 0
    right_boundary: int = 0


@dataclasses.dataclass
class Intersection:
    id: int
    center: np.ndarray
    polygon: np.ndarray
    grid: tuple
    phase_offset: float
    green: tuple  # green seconds of phases NS, EW
    stop_lines: dict = dataclasses.field(default_factory=dict)  # arm -> stop polygon id
    incoming: dict = dataclasses.field(default_factory=dict)  # arm -> lane group id
    outgoing: dict = dataclasses.field(default_factory=dict)

    @property
    def cycle(self) -> float:
        return sum(self.green) + len(PHASES) * (YELLOW_S + ALL_RED_S)

    def phase_state(self, phase: int, t: float) -> int:
        """0 green, 1 yellow, 2 red for light phase ``phase`` at time ``t`` (seconds)."""
        durs = self.green
        tt = (t + self.phase_offset) % self.cycle
        start = 0.0
        for p, g in enumerate(durs):
            if p == phase:
                if start <= tt < start + g:
                    return 0
                if start + g <= tt < start + g + YELLOW_S:
                    return 1
                return 2
            start += g + YELLOW_S + ALL_RED_S
        return 2


@dataclasses.dataclass
class Crosswalk:
    id: int
    polygon: np.ndarray
    start: np.ndarray  # pedestrian crossing line end points (on walkways)
    end: np.ndarray
    intersection: Optional[int]


@dataclasses.dataclass
class StopLine:
    id: int
    polygon: np.ndarray
    lanes: list
    intersection: int


@dataclasses.dataclass
class Edge:
    id: int
    center: Path  # road centre line (median), in the forward direction
    a: tuple  # grid index of the start intersection
    b: Optional[tuple]  # None for a stub
    a_arm: str  # arm side at a
    b_arm: Optional[str]
    amplitude: float
    groups: tuple = ()  # (forward group id, backward group id)
    stub_dir: Optional[str] = None
    median: Optional[np.ndarray] = None  # per centre-line vertex: half width of the painted median


class WorldMap:
    """The road network of one synthetic dataset (see module docstring)."""

    def __init__(self, seed: int, nx: int = 3, ny: int = 3, spacing: float = 170.0,
                 origin=(664430.0, 3997170.0)):
        self.seed = seed
        self.nx, self.ny, self.spacing = nx, ny, spacing
        self.origin = np.asarray(origin, dtype=np.float64)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x3A9]))
        self._ids = {}
        self.lanes: dict[int, Lane] = {}
        self.connectors: dict[int, Connector] = {}
        self.groups: dict[int, LaneGroup] = {}
        self.group_connectors: dict[int, GroupConnector] = {}
        self.intersections: dict[int, Intersection] = {}
        self.int_at: dict[tuple, int] = {}
        self.crosswalks: list[Crosswalk] = []
        self.stop_lines: dict[int, StopLine] = {}
        self.walkways: list[np.ndarray] = []
        self.carparks: list[np.ndarray] = []
        self.road_segments: list[np.ndarray] = []
        self.generic_drivable: list[np.ndarray] = []
        self.boundaries: dict[int, tuple] = {}  # id -> (polyline, type) 0 dashed, 2 solid, 3 unknown
        self.edges: dict[int, Edge] = {}
        self.static_boxes: list[dict] = []  # parked cars (annotated) in carparks
        self.buildings: list[np.ndarray] = []  # [x, y, heading, l, w, h] (not annotated)
        self.light_heads: list[dict] = []  # render helpers: position + (intersection, phase, arm)
        self._build(rng)

    # -- ids --------------------------------------------------------------------------------
    _BASES = dict(lane=100000, connector=200000, group=300000, gconn=400000, inter=500000,
                  boundary=600000, baseline=700000, stop=800000, crosswalk=810000,
                  walkway=820000, carpark=830000, road=840000, generic=850000, light=860000,
                  dubins=870000)

    def _new_id(self, kind: str) -> int:
        n = self._ids.get(kind, 0)
        self._ids[kind] = n + 1
        return self._BASES[kind] + n

    def _boundary(self, xy, btype) -> int:
        bid = self._new_id("boundary")
        self.boundaries[bid] = (np.asarray(xy), btype)
        return bid

    # -- construction -----------------------------------------------------------------------
    def _build(self, rng):
        sp = self.spacing
        for i in range(self.nx):
            for j in range(self.ny):
                iid = self._new_id("inter")
                c = np.array([i * sp, j * sp])
                oc = np.array([[INT_H, ROAD_HALF], [ROAD_HALF, INT_H], [-ROAD_HALF, INT_H],
                               [-INT_H, ROAD_HALF], [-INT_H, -ROAD_HALF], [-ROAD_HALF, -INT_H],
                               [ROAD_HALF, -INT_H], [INT_H, -ROAD_HALF]])
                self.intersections[iid] = Intersection(
                    id=iid, center=c, polygon=c + oc, grid=(i, j),
                    phase_offset=float(rng.uniform(0, 60)),
                    green=(float(rng.uniform(12, 20)), float(rng.uniform(12, 20))))
                self.int_at[(i, j)] = iid
        # edges
        for i in range(self.nx):
            for j in range(self.ny):
                for arm, (dx, dy) in DIRS.items():
                    nb = (i + int(dx), j + int(dy))
                    inside = 0 <= nb[0] < self.nx and 0 <= nb[1] < self.ny
                    if inside and arm in ("E", "N"):
                        self._add_edge((i, j), arm, nb, rng)
                    elif not inside:
                        self._add_edge((i, j), arm, None, rng)
        for inter in self.intersections.values():
            self._add_intersection_parts(inter, rng)
        self._add_blocks(rng)

    def _add_edge(self, a, arm, b, rng):
        eid = len(self.edges)
        u = np.array(DIRS[arm])
        nrm = np.array([-u[1], u[0]])
        ca = self.intersections[self.int_at[a]].center
        p0 = ca + u * INT_H
        if b is None:
            p1 = ca + u * (INT_H + STUB_LEN)
            amp = 0.0
        else:
            p1 = self.intersections[self.int_at[b]].center - u * INT_H
            # peak curvature 4 A (pi / 107 m)^2: 1 / 58 m for A = 5 (tighter curves make NAVSIM's
            # TTC, a straight-ahead projection, fire on oncoming traffic in the curve)
            amp = float(rng.choice([0.0, 0.0, 3.0, -3.0, 5.0, -5.0]))
        L = float(np.linalg.norm(p1 - p0))
        t = np.linspace(0.0, 1.0, int(L) + 1)
        tp = np.clip((t - 0.1) / 0.8, 0.0, 1.0)
        center = p0[None] + t[:, None] * (p1 - p0)[None] + (amp * np.sin(np.pi * tp) ** 4)[:, None] * nrm[None]
        # curved roads get a painted median (each direction's lanes move MEDIAN_HALF away from the
        # centre line, tapering to 0 where the bump is flat, so the connectors are unchanged):
        # NAVSIM's TTC projects the ego box straight ahead for up to 0.9 s, which on a 58 m bend
        # reaches ~1.7 m into the next lane; without a median that is the oncoming lane
        med = (MEDIAN_HALF * np.sin(np.pi * tp) ** 2) if amp != 0.0 else np.zeros_like(t)
        edge = Edge(id=eid, center=Path(center), a=a, b=b, a_arm=arm,
                    b_arm=OPPOSITE[arm] if b is not None else None, amplitude=amp,
                    stub_dir=arm if b is None else None, median=med)
        speed = float(rng.choice([11.18, 13.41, 15.65])) if b is not None else 11.18
        # boundary polylines shared by neighbouring polygons, simplified once (forward order), so
        # that adjacent lanes / roadblocks have identical edges (no slivers between them). Keys
        # (side, |nominal offset|): side +1 = left of the forward centre line (backward lanes),
        # -1 = right (forward lanes); the actual offset adds side * median.
        mags = [round(k * LANE_W, 6) for k in range(LANES_PER_DIR + 1)] + [round(ROAD_HALF, 6)]
        tol = 0.02
        while True:
            B = {(sd, d): simplify(offset_polyline(center, sd * (d + med)), tol) for sd in (1, -1) for d in mags}
            B["c"] = simplify(center, tol)  # the centre line (= B[(+-1, 0)] without a median)
            rh = round(ROAD_HALF, 6)
            pairs = [("c", (1, rh)), ("c", (-1, rh)), ((1, rh), (-1, rh))]
            pairs += [((sd, mags[k]), (sd, mags[k + 1])) for sd in (1, -1) for k in range(LANES_PER_DIR)]
            if max(len(B[x]) + len(B[y]) for x, y in pairs) <= MAX_POLY_VERTICES:
                break
            tol *= 1.5

        def bnd(d, forward):
            """Boundary at offset d <= 0 (right of the travel direction) of the forward / backward
            direction, in travel order."""
            key = (-1 if forward else 1, round(-d, 6))
            return B[key] if forward else B[key][::-1]

        groups = []
        for forward in (True, False):
            cxy = center if forward else center[::-1]
            md = med if forward else med[::-1]
            gid = self._new_id("group")
            gl = self._boundary(offset_polyline(cxy, -md), 3)
            gr = self._boundary(offset_polyline(cxy, -LANE_HALF - md), 2)
            lanes = []
            prev_right = gl
            for k in range(LANES_PER_DIR):
                lid = self._new_id("lane")
                cl = resample(offset_polyline(cxy, -(k + 0.5) * LANE_W - md), 1.0)
                left = offset_polyline(cxy, -k * LANE_W - md)
                right = offset_polyline(cxy, -(k + 1) * LANE_W - md)
                rb = gr if k == LANES_PER_DIR - 1 else self._boundary(right, 0)
                lane = Lane(id=lid, group=gid, index=k, path=Path(cl), left=left, right=right,
                            polygon=np.concatenate([bnd(-(k + 1) * LANE_W, forward),
                                                    bnd(-k * LANE_W, forward)[::-1]]), speed_limit=speed,
                            edge=eid, left_boundary=prev_right, right_boundary=rb)
                if b is None:
                    lane.stub_out = forward
                    lane.stub_in = not forward
                prev_right = rb
                self.lanes[lid] = lane
                lanes.append(lid)
            # the roadblock reaches the centre line: the painted median is drivable road (nuPlan
            # roadblocks cover the carriageway; NAVSIM's LQR tracker cuts these S-bends by ~0.6 m)
            # but in no lane
            ctr = B["c"] if forward else B["c"][::-1]
            grp = LaneGroup(id=gid, lanes=lanes,
                            polygon=np.concatenate([bnd(-ROAD_HALF, forward), ctr[::-1]]),
                            edge=eid, forward=forward, left_boundary=gl, right_boundary=gr)
            ia = self.int_at[a]
            ib = self.int_at[b] if b is not None else None
            if forward:
                grp.from_int, grp.from_arm = ia, arm
                grp.to_int, grp.to_arm = ib, edge.b_arm
            else:
                grp.from_int, grp.from_arm = ib, edge.b_arm
                grp.to_int, grp.to_arm = ia, arm
            self.groups[gid] = grp
            groups.append(gid)
            # register at intersections
            if grp.to_int is not None:
                self.intersections[grp.to_int].incoming[grp.to_arm] = gid
            if grp.from_int is not None:
                self.intersections[grp.from_int].outgoing[grp.from_arm] = gid
        edge.groups = tuple(groups)
        self.edges[eid] = edge
        self.road_segments.append(np.concatenate([B[(-1, rh)], B[(1, rh)][::-1]]))
        for side in (1.0, -1.0):
            near, far = side * (ROAD_HALF + WALK_GAP + med), side * (ROAD_HALF + WALK_GAP + WALK_W + med)
            self.walkways.append(band_polygon(center, far, near) if side > 0 else band_polygon(center, near, far))
        if b is not None and amp == 0.0 and rng.uniform() < 0.8:
            # mid-block crosswalk
            mid = 0.5 * (p0 + p1)
            cw = rect_polygon(mid[0], mid[1], math.atan2(u[1], u[0]), CROSSWALK_D,
                              2 * (ROAD_HALF + WALK_GAP + 1.0))
            w = ROAD_HALF + WALK_GAP + 1.5
            self.crosswalks.append(Crosswalk(self._new_id("crosswalk"), cw, mid + nrm * w,
                                             mid - nrm * w, None))

    def _add_intersection_parts(self, inter: Intersection, rng):
        c = inter.center
        # stop lines, crosswalks, corner walkways per arm
        for arm, (dx, dy) in DIRS.items():
            u = np.array([dx, dy])
            nrm = np.array([-u[1], u[0]])
            heading_in = math.atan2(-u[1], -u[0])
            gin = inter.incoming[arm]
            # incoming lanes lie on the right of the inbound heading -u, i.e. on the +nrm side... check:
            # heading -u has left normal -nrm, so its right side is +nrm.
            a0 = c + u * INT_H
            a1 = c + u * (INT_H + STOP_D)
            sp = np.array([a0, a1, a1 + nrm * LANE_HALF, a0 + nrm * LANE_HALF])
            sid = self._new_id("stop")
            self.stop_lines[sid] = StopLine(sid, sp, list(self.groups[gin].lanes), inter.id)
            inter.stop_lines[arm] = sid
            # inside the octagon; its ends lie on the corner walkways (lateral offset at this arm
            # distance: the chamfer's walkway band)
            da = INT_H - CROSSWALK_IN - CROSSWALK_D / 2
            m = c + u * da
            w = INT_H + ROAD_HALF + WALK_GAP + WALK_W / 2 - da  # mid-line of the corner walkway band
            cw = rect_polygon(m[0], m[1], math.atan2(u[1], u[0]), CROSSWALK_D, 2 * (w + 0.6))
            self.crosswalks.append(Crosswalk(self._new_id("crosswalk"), cw, m + nrm * w, m - nrm * w,
                                             inter.id))
            # corner walkway between this arm (its +nrm side) and the arm on that side
            o = nrm
            q = np.array([
                c + u * INT_H + o * (ROAD_HALF + WALK_GAP),
                c + u * INT_H + o * (ROAD_HALF + WALK_GAP + WALK_W),
                c + o * INT_H + u * (ROAD_HALF + WALK_GAP + WALK_W),
                c + o * INT_H + u * (ROAD_HALF + WALK_GAP),
            ])
            self.walkways.append(q)
            # traffic light heads: on the far side of the intersection, right of the inbound traffic
            far = c - u * (INT_H + 1.0) + nrm * (ROAD_HALF + 1.5)
            axis = "EW" if arm in ("E", "W") else "NS"
            self.light_heads.append(dict(pos=far, heading=heading_in, intersection=inter.id,
                                         phase=PHASES.index(axis)))
        # connectors
        for arm in DIRS:
            gin = self.groups[inter.incoming[arm]]
            heading_dir = OPPOSITE[arm]  # direction of travel of inbound traffic
            axis = "EW" if arm in ("E", "W") else "NS"
            moves = [(TURN_STRAIGHT, OPPOSITE[arm], [(k, k) for k in range(LANES_PER_DIR)]),
                     (TURN_LEFT, LEFT_OF[heading_dir], [(0, 0)]),
                     (TURN_RIGHT, RIGHT_OF[heading_dir], [(LANES_PER_DIR - 1, LANES_PER_DIR - 1)])]
            for turn, out_arm, pairs in moves:
                gout = self.groups[inter.outgoing[out_arm]]
                gcid = self._new_id("gconn")
                conns = []
                for ki, ko in pairs:
                    li = self.lanes[gin.lanes[ki]]
                    lo = self.lanes[gout.lanes[ko]]
                    p0, h0 = li.path.xy[-1], li.path.heading[-1]
                    p3, h3 = lo.path.xy[0], lo.path.heading[0]
                    if turn == TURN_STRAIGHT:
                        xy = np.linspace(p0, p3, int(np.linalg.norm(p3 - p0)) + 2)
                        speed = li.speed_limit
                    else:
                        xy = resample(bezier(p0, h0, p3, h3, n=80), 1.0)
                        speed = 8.94 if turn == TURN_LEFT else 6.71
                    left = offset_polyline(xy, LANE_W / 2)
                    right = offset_polyline(xy, -LANE_W / 2)
                    cid = self._new_id("connector")
                    con = Connector(id=cid, exit_lane=li.id, entry_lane=lo.id, group_connector=gcid,
                                    intersection=inter.id, speed_limit=speed,
                                    stop_line=inter.stop_lines[arm], turn=turn, path=Path(xy),
                                    polygon=side_polygon(right, left), left=left,
                                    right=right, axis=axis)
                    con.left_boundary = self._boundary(left, 3)
                    con.right_boundary = self._boundary(right, 3)
                    self.connectors[cid] = con
                    li.successors.append(cid)
                    lo.predecessors.append(cid)
                    conns.append(cid)
                first, last = self.connectors[conns[0]], self.connectors[conns[-1]]
                poly = side_polygon(last.right, first.left)
                self.group_connectors[gcid] = GroupConnector(
                    gcid, gin.id, gout.id, inter.id, conns, poly,
                    left_boundary=first.left_boundary, right_boundary=last.right_boundary)

    def _add_blocks(self, rng):
        """Carparks with parked cars, and buildings, along the roads (outside the walkways)."""
        setback = ROAD_HALF + WALK_GAP + WALK_W + 1.5
        for edge in self.edges.values():
            if edge.b is None:
                continue
            c = edge.center
            for side in (1.0, -1.0):
                s = 35.0
                while s < c.length - 45.0:
                    kind = rng.uniform()
                    seg_len = float(rng.uniform(18, 35))
                    if s + seg_len > c.length - 35.0:
                        break
                    mid_s = s + seg_len / 2
                    (p, h) = c.interp(mid_s)
                    nrm = np.array([-math.sin(h), math.cos(h)]) * side
                    if kind < 0.25:
                        depth = 16.0
                        ctr = p + nrm * (setback + depth / 2)
                        poly = rect_polygon(ctr[0], ctr[1], h, seg_len, depth)
                        self.carparks.append(poly)
                        # one row of parked cars, perpendicular parking
                        n = int(seg_len // 3.0)
                        for q in range(n):
                            if rng.uniform() < 0.35:
                                continue
                            along = -seg_len / 2 + 1.5 + q * 3.0
                            pc = p + np.array([math.cos(h), math.sin(h)]) * along + nrm * (setback + depth - 3.2)
                            self.static_boxes.append(dict(
                                name="vehicle", xy=pc, heading=h + math.pi / 2 * side,
                                lwh=(4.6, 1.9, 1.6), color=tuple(int(x) for x in rng.integers(40, 230, 3))))
                    elif kind < 0.85:
                        depth = float(rng.uniform(10, 25))
                        ctr = p + nrm * (setback + 2.0 + depth / 2)
                        self.buildings.append(np.array([ctr[0], ctr[1], h, seg_len - 2.0, depth,
                                                        float(rng.uniform(6, 22))]))
                    s += seg_len + float(rng.uniform(2, 8))

    # -- queries ----------------------------------------------------------------------------
    def element(self, eid: int):
        return self.lanes.get(eid) or self.connectors[eid]

    def element_path(self, eid: int) -> Path:
        return self.element(eid).path

    def roadblock_of(self, eid: int) -> int:
        if eid in self.lanes:
            return self.lanes[eid].group
        return self.connectors[eid].group_connector

    def light_state(self, connector_id: int, t: float) -> int:
        con = self.connectors[connector_id]
        inter = self.intersections[con.intersection]
        return inter.phase_state(PHASES.index(con.axis), t)

    def drivable_polygons(self) -> list:
        """Polygons whose union is NAVSIM's drivable area for the DAC check (roadblocks,
        roadblock connectors, intersections, carparks), local frame."""
        return ([g.polygon for g in self.groups.values()]
                + [g.polygon for g in self.group_connectors.values()]
                + [i.polygon for i in self.intersections.values()] + list(self.carparks))

    def successors(self, eid: int) -> list:
        if eid in self.lanes:
            return list(self.lanes[eid].successors)
        return [self.connectors[eid].entry_lane]

    # -- GeoPackage layer tables --------------------------------------------------------------
    def layer_tables(self) -> dict:
        """All map layers as ``{layer: {"geometry_type": str, "rows": [dict]}}``.

        Each row has ``fid``, ``geometry`` (numpy [V, 2] global coordinates; polygons as open
        rings, points as [1, 2]) and the nuPlan columns of that layer (see the fixture README).
        Linestrings are simplified (RDP, 2 cm) so that the PDM scorer's padded sizes hold."""
        o = self.origin

        def g(xy):
            return np.asarray(xy, dtype=np.float64) + o

        T = {}

        def layer(name, gtype, rows):
            T[name] = {"geometry_type": gtype, "rows": rows}

        layer("lanes_polygons", "POLYGON", [
            dict(fid=l.id, geometry=g(l.polygon), lane_fid=l.id, lane_index=l.index,
                 lane_group_fid=l.group, lane_type_fid=0, speed_limit_mps=l.speed_limit,
                 left_boundary_fid=l.left_boundary, right_boundary_fid=l.right_boundary)
            for l in self.lanes.values()])
        layer("lane_groups_polygons", "POLYGON", [
            dict(fid=gp.id, geometry=g(gp.polygon), left_boundary_fid=gp.left_boundary,
                 right_boundary_fid=gp.right_boundary) for gp in self.groups.values()])
        rows = []
        for c in self.connectors.values():
            gc = self.group_connectors[c.group_connector]
            rows.append(dict(fid=c.id, geometry=g(simplify(c.path.xy, 0.02)), exit_lane_fid=c.exit_lane,
                             entry_lane_fid=c.entry_lane, exit_lane_group_fid=gc.from_group,
                             entry_lane_group_fid=gc.to_group, lane_group_connector_fid=gc.id,
                             intersection_fid=c.intersection, speed_limit_mps=c.speed_limit,
                             traffic_light_stop_line_fids=str(c.stop_line), turn_type_fid=c.turn))
        layer("lane_connectors", "LINESTRING", rows)
        layer("gen_lane_connectors_scaled_width_polygons", "POLYGON", [
            dict(fid=c.id, geometry=g(c.polygon), lane_connector_fid=c.id,
                 left_boundary_fid=c.left_boundary, right_boundary_fid=c.right_boundary)
            for c in self.connectors.values()])
        layer("lane_group_connectors", "POLYGON", [
            dict(fid=gc.id, geometry=g(gc.polygon), from_lane_group_fid=gc.from_group,
                 to_lane_group_fid=gc.to_group, intersection_fid=gc.intersection,
                 left_boundary_fid=gc.left_boundary, right_boundary_fid=gc.right_boundary)
            for gc in self.group_connectors.values()])
        rows = []
        bp = self._BASES["baseline"]
        for n, l in enumerate(self.lanes.values()):
            rows.append(dict(fid=bp + n, geometry=g(simplify(l.path.xy, 0.02)), lane_fid=l.id,
                             lane_connector_fid=None, path_type_fid=0))
        n0 = len(rows)
        for n, c in enumerate(self.connectors.values()):
            rows.append(dict(fid=bp + n0 + n, geometry=g(simplify(c.path.xy, 0.02)), lane_fid=None,
                             lane_connector_fid=c.id, path_type_fid=0))
        layer("baseline_paths", "LINESTRING", rows)
        layer("boundaries", "LINESTRING", [dict(fid=b, geometry=g(simplify(xy, 0.02)), boundary_type_fid=t)
                                           for b, (xy, t) in self.boundaries.items()])
        layer("intersections", "POLYGON", [dict(fid=i.id, geometry=g(i.polygon),
                                                intersection_type_fid=0)
                                           for i in self.intersections.values()])
        layer("stop_polygons", "POLYGON", [
            dict(fid=s.id, geometry=g(s.polygon), stop_polygon_type_fid=2,
                 lane_fids=",".join(str(x) for x in s.lanes), intersection_fid=s.intersection)
            for s in self.stop_lines.values()])
        layer("crosswalks", "POLYGON", [dict(fid=c.id, geometry=g(c.polygon)) for c in self.crosswalks])

        def simple(name, kind, polys):
            b = self._BASES[kind]
            layer(name, "POLYGON", [dict(fid=b + n, geometry=g(p)) for n, p in enumerate(polys)])

        simple("walkways", "walkway", self.walkways)
        simple("carpark_areas", "carpark", self.carparks)
        simple("generic_drivable_areas", "generic", self.generic_drivable)
        simple("road_segments", "road", self.road_segments)
        rows = []
        b = self._BASES["light"]
        n = 0
        for c in self.connectors.values():
            lane = self.lanes[c.exit_lane]
            rows.append(dict(fid=b + n, geometry=g(lane.path.xy[-1:]), lane_connector_fid=c.id))
            n += 1
        layer("traffic_lights", "POINT", rows)
        b = self._BASES["dubins"]
        layer("dubins_nodes", "POINT", [dict(fid=b + n, geometry=g(l.path.xy[:1]), lane_fid=l.id)
                                        for n, l in enumerate(self.lanes.values())])
        return T

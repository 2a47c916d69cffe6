"""nuPlan GeoPackage maps read with sqlite3 and an own WKB decoder (no shapely / GDAL).

`NuPlanMap` mirrors the parts of nuPlan's `NuPlanMap` (nuplan/common/maps/nuplan_map/nuplan_map.py,
devkit v1.2) that NAVSIM uses: layers by `SemanticMapLayer` name, object ids = GeoPackage fids as
strings, topology (lane -> lane group, connector exit/entry lanes, roadblock connectors, interior
edges), speed limits, baseline paths, and `get_proximal_map_objects(point, radius, layers)`.

Proximity semantics (as nuPlan): an object is returned when its geometry (polygon with holes,
linestring or point; closed sets, touching counts) intersects the axis-aligned square
[x - r, x + r] x [y - r, y + r] - a square patch, not a disc. Objects come back in fid order.
LANE_CONNECTOR proximity is tested on the `lane_connectors` linestrings (as nuPlan does); the
connector's `.polygon` comes from `gen_lane_connectors_scaled_width_polygons`.
DRIVABLE_AREA = road_segments + intersections + generic_drivable_areas + carpark_areas.

Coordinates come back in the CRS named by `meta.projectedCoordSystem`, as nuPlan's `to_crs` gives
them: layers stored in that CRS (or with an undefined srs -1 / 0) are returned as stored; layers in
EPSG:4326 (lon, lat) are projected to the UTM zone with `crs.lonlat_to_utm` (agrees with PROJ to
~1e-8 m); any other srs raises `MapLayerError`.

Maps are loaded once per process: `get_map(path)` caches `NuPlanMap` objects by resolved path, layers
are read lazily on first use, and pickling a map (to a worker process) sends only its path.
"""

from __future__ import annotations

import dataclasses
import os
import sqlite3
import struct
import threading
from pathlib import Path
from typing import Any

import numpy as np

from resad_jax.data.crs import lonlat_to_utm


class DataFormatError(ValueError):
    """A data file exists but does not have the expected format. The message names the file."""


class MapLayerError(DataFormatError):
    """A map lacks a layer (or a column) that is needed."""


# SemanticMapLayer name -> GeoPackage table (nuPlan v1.2 `_vector_layer_mapping`).
VECTOR_LAYERS = {
    "LANE": "lanes_polygons",
    "ROADBLOCK": "lane_groups_polygons",
    "INTERSECTION": "intersections",
    "STOP_LINE": "stop_polygons",
    "CROSSWALK": "crosswalks",
    "SPEED_BUMP": "speed_bumps",
    "DRIVABLE_AREA": "drivable_area",
    "LANE_CONNECTOR": "lane_connectors",
    "ROADBLOCK_CONNECTOR": "lane_group_connectors",
    "BASELINE_PATHS": "baseline_paths",
    "BOUNDARIES": "boundaries",
    "WALKWAYS": "walkways",
    "PUDO": "pudo_zones",
    "CARPARK_AREA": "carpark_areas",
}
LANE_CONNECTOR_POLYGON_LAYER = "gen_lane_connectors_scaled_width_polygons"
DRIVABLE_AREA_PARTS = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")
# The tables NAVSIM needs (the reader, the BEV target, the PDM drivable-area map, the route).
REQUIRED_TABLES = (
    "lanes_polygons",
    "lane_groups_polygons",
    "lane_connectors",
    LANE_CONNECTOR_POLYGON_LAYER,
    "lane_group_connectors",
    "baseline_paths",
    "boundaries",
    "intersections",
    "stop_polygons",
    "crosswalks",
    "walkways",
    "carpark_areas",
    "generic_drivable_areas",
    "road_segments",
)
MAP_LOCATIONS = ("sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")


# --------------------------------------------------------------------------------------------------
# WKB / GeoPackage binary geometry
# --------------------------------------------------------------------------------------------------

_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}
_WKB_NAMES = {1: "Point", 2: "LineString", 3: "Polygon", 4: "MultiPoint", 5: "MultiLineString", 6: "MultiPolygon",
              7: "GeometryCollection"}


@dataclasses.dataclass
class Geometry:
    """A decoded 2-D geometry (z / m dropped).

    kind: Point | LineString | Polygon | MultiPoint | MultiLineString | MultiPolygon | Empty.
    data: Point -> float64 [2]; LineString -> float64 [V, 2]; Polygon -> list of rings float64 [V, 2]
    (exterior first, as stored, i.e. closed: last vertex == first); Multi* -> list of the single kinds.
    """

    kind: str
    data: Any

    @property
    def exterior(self) -> np.ndarray:
        """Exterior ring [V, 2] of a Polygon (first polygon of a MultiPolygon)."""
        if self.kind == "Polygon":
            return self.data[0]
        if self.kind == "MultiPolygon":
            return self.data[0][0]
        raise TypeError(f"{self.kind} has no exterior ring")

    @property
    def coords(self) -> np.ndarray:
        """[V, 2] vertices of a LineString / Point (Point -> [1, 2])."""
        if self.kind == "LineString":
            return self.data
        if self.kind == "Point":
            return self.data[None, :]
        if self.kind == "MultiLineString":
            return np.concatenate(self.data, axis=0)
        raise TypeError(f"{self.kind} has no coordinate sequence")

    def bounds(self) -> np.ndarray:
        """[4] float64 (min_x, min_y, max_x, max_y); NaN for an empty geometry."""
        pts = self.all_points()
        if pts.shape[0] == 0:
            return np.full(4, np.nan)
        return np.concatenate([pts.min(axis=0), pts.max(axis=0)])

    def all_points(self) -> np.ndarray:
        k, d = self.kind, self.data
        if k == "Empty":
            return np.zeros((0, 2))
        if k == "Point":
            return d[None, :]
        if k == "LineString":
            return d
        if k == "Polygon":
            return np.concatenate(d, axis=0) if d else np.zeros((0, 2))
        parts = [Geometry(k[5:], p).all_points() for p in d]
        return np.concatenate(parts, axis=0) if parts else np.zeros((0, 2))


def _read_wkb(buf: bytes, off: int):
    """Decode one WKB geometry at `off`; returns (Geometry, new offset)."""
    order = buf[off]
    if order not in (0, 1):
        raise ValueError(f"bad WKB byte-order byte {order} at offset {off}")
    end = "<" if order == 1 else ">"
    (gtype,) = struct.unpack_from(end + "I", buf, off + 1)
    off += 5
    ndim = 2
    if gtype & 0x20000000:  # EWKB SRID
        off += 4
    if gtype & 0x80000000:
        ndim += 1
    if gtype & 0x40000000:
        ndim += 1
    gtype &= 0x0FFFFFFF
    if gtype >= 1000:
        ndim = {1: 3, 2: 3, 3: 4}[gtype // 1000]
        gtype %= 1000
    if gtype not in _WKB_NAMES:
        raise ValueError(f"unsupported WKB geometry type {gtype}")

    def points(n, off):
        arr = np.frombuffer(buf, dtype=end + "f8", count=n * ndim, offset=off).reshape(n, ndim)
        return np.ascontiguousarray(arr[:, :2], dtype=np.float64), off + 8 * n * ndim

    if gtype == 1:
        p, off = points(1, off)
        return Geometry("Point", p[0]), off
    if gtype == 2:
        (n,) = struct.unpack_from(end + "I", buf, off)
        p, off = points(n, off + 4)
        return Geometry("LineString", p), off
    if gtype == 3:
        (nr,) = struct.unpack_from(end + "I", buf, off)
        off += 4
        rings = []
        for _ in range(nr):
            (n,) = struct.unpack_from(end + "I", buf, off)
            p, off = points(n, off + 4)
            rings.append(p)
        return Geometry("Polygon" if rings else "Empty", rings), off
    (n,) = struct.unpack_from(end + "I", buf, off)
    off += 4
    parts = []
    for _ in range(n):
        g, off = _read_wkb(buf, off)
        parts.append(g)
    if gtype == 7:
        raise ValueError("GeometryCollection is not supported in nuPlan map layers")
    return Geometry(_WKB_NAMES[gtype], [g.data for g in parts]), off


def decode_gpkg_geometry(blob: bytes) -> tuple[Geometry, int]:
    """GeoPackage binary (header 'GP' + WKB) or plain WKB -> (Geometry, srs_id or -1)."""
    if blob is None:
        return Geometry("Empty", None), -1
    blob = bytes(blob)
    srs_id = -1
    off = 0
    if blob[:2] == b"GP":
        flags = blob[3]
        end = "<" if flags & 1 else ">"
        (srs_id,) = struct.unpack_from(end + "i", blob, 4)
        env = (flags >> 1) & 7
        if env not in _ENVELOPE_BYTES:
            raise ValueError(f"bad GeoPackage envelope indicator {env}")
        off = 8 + _ENVELOPE_BYTES[env]
        if flags & 0x10:
            return Geometry("Empty", None), srs_id
    g, _ = _read_wkb(blob, off)
    return g, srs_id


def _map_coords(geom: Geometry, fn) -> Geometry:
    """Apply fn([V, 2]) -> [V, 2] to every coordinate array of a geometry."""
    k, d = geom.kind, geom.data
    if k == "Empty":
        return geom
    if k == "Point":
        return Geometry(k, fn(d[None])[0])
    if k == "LineString":
        return Geometry(k, fn(d))
    if k == "Polygon":
        return Geometry(k, [fn(r) for r in d])
    return Geometry(k, [_map_coords(Geometry(k[5:], p), fn).data for p in d])


# --------------------------------------------------------------------------------------------------
# Geometry predicates (numpy, closed sets)
# --------------------------------------------------------------------------------------------------


def _segments(geom: Geometry) -> np.ndarray:
    """All segments [S, 2, 2] of a geometry's rings / lines."""
    k, d = geom.kind, geom.data
    lines = []
    if k == "LineString":
        lines = [d]
    elif k == "Polygon":
        lines = list(d)
    elif k == "MultiLineString":
        lines = list(d)
    elif k == "MultiPolygon":
        lines = [r for poly in d for r in poly]
    segs = [np.stack([ln[:-1], ln[1:]], axis=1) for ln in lines if len(ln) >= 2]
    return np.concatenate(segs, axis=0) if segs else np.zeros((0, 2, 2))


def segments_intersect_box(segs: np.ndarray, box) -> np.ndarray:
    """[S] bool: does segment s touch the closed box (min_x, min_y, max_x, max_y)? (Liang-Barsky)."""
    x0, y0, x1, y1 = box
    p = segs[:, 0]
    d = segs[:, 1] - segs[:, 0]
    t0 = np.zeros(len(segs))
    t1 = np.ones(len(segs))
    ok = np.ones(len(segs), dtype=bool)
    for axis, lo, hi in ((0, x0, x1), (1, y0, y1)):
        dd = d[:, axis]
        pp = p[:, axis]
        par = dd == 0
        ok &= ~par | ((pp >= lo) & (pp <= hi))
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (lo - pp) / dd
            tb = (hi - pp) / dd
        tmin = np.where(par, -np.inf, np.minimum(ta, tb))
        tmax = np.where(par, np.inf, np.maximum(ta, tb))
        t0 = np.maximum(t0, tmin)
        t1 = np.minimum(t1, tmax)
    return ok & (t0 <= t1)


def point_in_rings(pt, rings) -> bool:
    """Even-odd test of point `pt` [2] against polygon rings (holes excluded). Boundary: undefined side."""
    x, y = float(pt[0]), float(pt[1])
    inside = False
    for r in rings:
        a = r[:-1]
        b = r[1:]
        cond = (a[:, 1] > y) != (b[:, 1] > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xi = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
        inside ^= bool(np.count_nonzero(cond & (x < xi)) % 2)
    return inside


def point_on_segments(pt, segs, eps=1e-12) -> bool:
    if len(segs) == 0:
        return False
    a, b = segs[:, 0], segs[:, 1]
    ab = b - a
    ap = np.asarray(pt) - a
    cross = ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]
    dot = np.sum(ap * ab, axis=1)
    return bool(np.any((np.abs(cross) <= eps * (1 + np.abs(ab).sum(1))) & (dot >= 0) & (dot <= np.sum(ab * ab, axis=1))))


def geometry_intersects_box(geom: Geometry, box) -> bool:
    """Closed intersection test of a geometry with the box (min_x, min_y, max_x, max_y)."""
    k = geom.kind
    if k == "Empty":
        return False
    if k == "Point":
        return bool(box[0] <= geom.data[0] <= box[2] and box[1] <= geom.data[1] <= box[3])
    if k == "MultiPoint":
        return any(geometry_intersects_box(Geometry("Point", p), box) for p in geom.data)
    segs = _segments(geom)
    if len(segs) and np.any(segments_intersect_box(segs, box)):
        return True
    if k == "Polygon":
        return point_in_rings(((box[0] + box[2]) / 2, (box[1] + box[3]) / 2), geom.data)
    if k == "MultiPolygon":
        c = ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
        return any(point_in_rings(c, poly) for poly in geom.data)
    return False


def geometry_contains_point(geom: Geometry, pt) -> bool:
    """Polygon interior test (shapely `contains`: points on the boundary are not contained)."""
    if geom.kind == "Polygon":
        polys = [geom.data]
    elif geom.kind == "MultiPolygon":
        polys = geom.data
    else:
        return False
    for poly in polys:
        if point_on_segments(pt, _segments(Geometry("Polygon", poly))):
            continue
        if point_in_rings(pt, poly):
            return True
    return False


# --------------------------------------------------------------------------------------------------
# Layers and map objects
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class VectorLayer:
    """One GeoPackage feature table: fids int64 [M], geometries, attribute columns, bounds [M, 4]."""

    name: str
    fids: np.ndarray
    geometries: list
    columns: dict
    bounds: np.ndarray
    geometry_type: str

    def __len__(self) -> int:
        return len(self.fids)

    def column(self, name: str, path: str = "") -> list:
        if name not in self.columns:
            raise MapLayerError(
                f"{path}: layer {self.name!r} has no column {name!r} (expected nuPlan's GeoPackage schema; "
                f"columns present: {sorted(self.columns)})"
            )
        return self.columns[name]

    def row(self, i: int) -> dict:
        return {k: v[i] for k, v in self.columns.items()}

    def index_of(self) -> dict:
        return {int(f): i for i, f in enumerate(self.fids)}


def _as_id(v) -> str | None:
    """An integer-valued fid column value -> id string ('12000'); NULL / NaN -> None."""
    if v is None:
        return None
    if isinstance(v, float):
        if np.isnan(v):
            return None
        v = int(v)
    if isinstance(v, str):
        return v.strip() or None
    return str(int(v))


def _as_float(v) -> float | None:
    if v is None:
        return None
    v = float(v)
    return None if np.isnan(v) else v


@dataclasses.dataclass
class MapObject:
    """A map object as NAVSIM uses it (a flattened view of nuPlan's Lane / LaneConnector / RoadBlock ...).

    id: the GeoPackage fid as a string. layer: SemanticMapLayer name ("LANE", "LANE_CONNECTOR", ...).
    geometry: the object's own geometry in its layer. polygon: float64 [V, 2] exterior ring (closed)
    for polygon objects (LANE_CONNECTOR: from gen_lane_connectors_scaled_width_polygons), else None.
    baseline_path: float64 [P, 2] centreline for LANE / LANE_CONNECTOR (from `baseline_paths`), else None.
    roadblock_id: LANE -> lane_group_fid; LANE_CONNECTOR -> lane_group_connector_fid; else None.
    speed_limit_mps: float or None (NULL in the map). incoming_edge_ids / outgoing_edge_ids /
    interior_edge_ids: lists of id strings (nuPlan's graph: lane <- connectors entering it, lane ->
    connectors leaving it; connector: exit lane -> connector -> entry lane; roadblock: its lanes;
    roadblock connector: its lane connectors). properties: the raw attribute row.
    """

    id: str
    layer: str
    geometry: Geometry
    polygon: np.ndarray | None = None
    baseline_path: np.ndarray | None = None
    roadblock_id: str | None = None
    speed_limit_mps: float | None = None
    incoming_edge_ids: list = dataclasses.field(default_factory=list)
    outgoing_edge_ids: list = dataclasses.field(default_factory=list)
    interior_edge_ids: list = dataclasses.field(default_factory=list)
    intersection_id: str | None = None
    stop_line_ids: list = dataclasses.field(default_factory=list)
    properties: dict = dataclasses.field(default_factory=dict)

    @property
    def linestring(self) -> np.ndarray:
        return self.geometry.coords


_MAP_CACHE: dict = {}
_MAP_CACHE_LOCK = threading.Lock()


def get_map(gpkg_path, map_name: str | None = None) -> "NuPlanMap":
    """The process-wide `NuPlanMap` for this GeoPackage (created once, layers loaded lazily)."""
    key = str(Path(gpkg_path).resolve())
    with _MAP_CACHE_LOCK:
        m = _MAP_CACHE.get(key)
        if m is None:
            m = NuPlanMap(key, map_name)
            _MAP_CACHE[key] = m
        return m


def resolve_map_path(maps_root, location: str, map_version: str = "nuplan-maps-v1.0") -> Path:
    """maps/<location>/<version>/map.gpkg with the version taken from maps/<map_version>.json."""
    maps_root = Path(maps_root)
    meta = maps_root / f"{map_version}.json"
    if not meta.is_file():
        raise FileNotFoundError(
            f"{meta}: map version file not found (expected nuPlan's {map_version}.json listing "
            f"{{location: {{'version': ...}}}} for {', '.join(MAP_LOCATIONS)})"
        )
    import json

    try:
        versions = json.loads(meta.read_text())
    except ValueError as e:
        raise DataFormatError(f"{meta}: not valid JSON (expected {{location: {{'version': ...}}}}): {e}") from e
    if location not in versions or "version" not in versions[location]:
        raise DataFormatError(f"{meta}: no entry {location!r} with a 'version' (has {sorted(versions)})")
    path = maps_root / location / str(versions[location]["version"]) / "map.gpkg"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: GeoPackage map of {location!r} not found (listed in {meta})")
    return path


class NuPlanMap:
    """Read-only nuPlan GeoPackage map (see the module docstring for the semantics)."""

    def __init__(self, path, map_name: str | None = None):
        self.path = str(path)
        if not os.path.isfile(self.path):
            raise FileNotFoundError(f"{self.path}: GeoPackage map not found")
        self._layers: dict = {}
        self._objects: dict = {}
        self._lock = threading.RLock()
        self._tables = None
        self._crs = None
        self.map_name = map_name or Path(self.path).parent.parent.name

    def __reduce__(self):  # workers: re-open through the per-process cache
        return (get_map, (self.path, self.map_name))

    # ---------------------------------------------------------------- sqlite access
    def _connect(self):
        try:
            con = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True)
            con.execute("SELECT count(*) FROM sqlite_master").fetchone()
        except sqlite3.DatabaseError as e:
            raise DataFormatError(f"{self.path}: not a readable SQLite/GeoPackage file: {e}") from e
        return con

    @property
    def tables(self) -> set:
        """Feature / attribute tables listed in gpkg_contents (plus all sqlite tables as a fallback)."""
        if self._tables is None:
            con = self._connect()
            try:
                names = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
                if "gpkg_contents" not in names:
                    raise DataFormatError(f"{self.path}: no gpkg_contents table (expected a GeoPackage)")
                listed = {r[0] for r in con.execute("SELECT table_name FROM gpkg_contents")}
                self._tables = listed & names
            finally:
                con.close()
        return self._tables

    @property
    def crs(self) -> str:
        """meta.projectedCoordSystem, e.g. 'EPSG:32611'."""
        if self._crs is None:
            if "meta" not in self.tables:
                raise MapLayerError(f"{self.path}: map layer 'meta' not found (expected key projectedCoordSystem)")
            con = self._connect()
            try:
                rows = dict(con.execute("SELECT key, value FROM meta").fetchall())
            finally:
                con.close()
            if "projectedCoordSystem" not in rows:
                raise MapLayerError(f"{self.path}: table 'meta' has no key 'projectedCoordSystem'")
            self._crs = rows["projectedCoordSystem"]
        return self._crs

    def missing_layers(self, required=REQUIRED_TABLES) -> list:
        """Required GeoPackage tables absent from this map (empty list = complete)."""
        have = self.tables
        return [t for t in list(required) + ["meta"] if t not in have]

    def load_layer(self, table: str) -> VectorLayer:
        """A GeoPackage table as a `VectorLayer` (cached). 'drivable_area' is nuPlan's union layer."""
        with self._lock:
            if table in self._layers:
                return self._layers[table]
            if table == "drivable_area":
                layer = self._drivable_area()
            else:
                layer = self._read_table(table)
            self._layers[table] = layer
            return layer

    def _drivable_area(self) -> VectorLayer:
        parts = [self.load_layer(t) for t in DRIVABLE_AREA_PARTS]
        return VectorLayer(
            name="drivable_area",
            fids=np.concatenate([p.fids for p in parts]),
            geometries=[g for p in parts for g in p.geometries],
            columns={"source_layer": [p.name for p in parts for _ in range(len(p))]},
            bounds=np.concatenate([p.bounds for p in parts], axis=0) if parts else np.zeros((0, 4)),
            geometry_type="POLYGON",
        )

    def _read_table(self, table: str) -> VectorLayer:
        if table not in self.tables:
            raise MapLayerError(
                f"{self.path}: map layer {table!r} not found (expected a GeoPackage table {table!r} listed in "
                f"gpkg_contents, as in nuPlan maps; the map has: {sorted(self.tables)})"
            )
        con = self._connect()
        try:
            info = con.execute(f'PRAGMA table_info("{table}")').fetchall()
            colnames = [r[1] for r in info]
            pk = [r[1] for r in info if r[5] == 1]
            fid_col = pk[0] if pk else ("fid" if "fid" in colnames else None)
            geo = con.execute(
                "SELECT column_name, geometry_type_name, srs_id FROM gpkg_geometry_columns WHERE table_name=?", (table,)
            ).fetchone() if "gpkg_geometry_columns" in {
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
            } else None
            geom_col = geo[0] if geo else None
            gtype = geo[1] if geo else "NONE"
            order = f' ORDER BY "{fid_col}"' if fid_col else ""
            rows = con.execute(f'SELECT * FROM "{table}"{order}').fetchall()
        except sqlite3.DatabaseError as e:
            raise DataFormatError(f"{self.path}: cannot read layer {table!r}: {e}") from e
        finally:
            con.close()
        fids, geoms, bounds = [], [], []
        columns = {c: [] for c in colnames if c not in (geom_col,)}
        gi = colnames.index(geom_col) if geom_col in colnames else None
        for i, r in enumerate(rows):
            for c, v in zip(colnames, r):
                if c in columns:
                    columns[c].append(v)
            fids.append(r[colnames.index(fid_col)] if fid_col else i)
            if gi is not None:
                try:
                    g, _ = decode_gpkg_geometry(r[gi])
                except (ValueError, struct.error, IndexError) as e:
                    raise DataFormatError(
                        f"{self.path}: layer {table!r} fid {fids[-1]}: undecodable geometry "
                        f"(expected GeoPackage binary WKB): {e}"
                    ) from e
                geoms.append(g)
                bounds.append(g.bounds())
        src = int(geo[2]) if geo else -1
        if gi is not None and src not in (-1, 0):
            target = self.crs
            tcode = int(target.split(":")[1]) if target.upper().startswith("EPSG:") else None
            if src != tcode:
                if src != 4326 or tcode is None or tcode // 100 not in (326, 327):
                    raise MapLayerError(
                        f"{self.path}: layer {table!r} is in srs {src}, the map's CRS is {target} (expected the layer "
                        f"in {target} or in EPSG:4326 to be projected to a UTM zone)"
                    )
                geoms = [_map_coords(g, lambda xy: lonlat_to_utm(xy, tcode)) for g in geoms]
                bounds = [g.bounds() for g in geoms]
        return VectorLayer(
            name=table,
            fids=np.asarray(fids, dtype=np.int64),
            geometries=geoms,
            columns=columns,
            bounds=np.asarray(bounds, dtype=np.float64).reshape(-1, 4),
            geometry_type=gtype,
        )

    # ---------------------------------------------------------------- nuPlan-like API
    def get_layer(self, layer: str) -> VectorLayer:
        """By SemanticMapLayer name ('LANE') or table name ('lanes_polygons')."""
        return self.load_layer(VECTOR_LAYERS.get(layer, layer))

    def _proximal_ids(self, layer: str, box) -> list:
        lay = self.get_layer(layer)
        b = lay.bounds
        if len(lay) == 0:
            return []
        cand = np.nonzero(
            (b[:, 0] <= box[2]) & (b[:, 2] >= box[0]) & (b[:, 1] <= box[3]) & (b[:, 3] >= box[1])
        )[0]
        return [str(int(lay.fids[i])) for i in cand if geometry_intersects_box(lay.geometries[i], box)]

    def get_proximal_map_objects(self, point, radius: float, layers) -> dict:
        """{layer: [MapObject]} whose geometry intersects the square of half-size `radius` around point (x, y)."""
        x, y = float(point[0]), float(point[1])
        box = (x - radius, y - radius, x + radius, y + radius)
        out = {}
        for layer in layers:
            name = getattr(layer, "name", layer)
            out[name] = [self.get_map_object(i, name) for i in self._proximal_ids(name, box)]
        return out

    def get_proximal_map_ids(self, point, radius: float, layers) -> dict:
        """{layer: [id str]} (same selection as `get_proximal_map_objects`, without building objects)."""
        x, y = float(point[0]), float(point[1])
        box = (x - radius, y - radius, x + radius, y + radius)
        return {getattr(lay, "name", lay): self._proximal_ids(getattr(lay, "name", lay), box) for lay in layers}

    def get_all_map_objects(self, point, layer: str) -> list:
        """Polygon objects of `layer` whose interior contains point (x, y) (nuPlan `get_all_map_objects`)."""
        if layer == "LANE_CONNECTOR":
            lay = self.load_layer(LANE_CONNECTOR_POLYGON_LAYER)
            ids = lay.column("lane_connector_fid", self.path)
        else:
            lay = self.get_layer(layer)
            ids = lay.fids
        out = []
        for i, g in enumerate(lay.geometries):
            b = lay.bounds[i]
            if b[0] <= point[0] <= b[2] and b[1] <= point[1] <= b[3] and geometry_contains_point(g, point):
                out.append(self.get_map_object(_as_id(ids[i]), layer))
        return out

    def is_in_layer(self, point, layer: str) -> bool:
        lay = self.get_layer(layer)
        return any(geometry_contains_point(g, point) for g in lay.geometries)

    def get_map_object(self, object_id, layer: str) -> MapObject:
        """The object `object_id` of `layer` (cached). Raises KeyError naming map, layer and id."""
        layer = getattr(layer, "name", layer)
        object_id = str(object_id)
        with self._lock:
            cache = self._objects.setdefault(layer, {})
            if object_id not in cache:
                cache[object_id] = self._build_object(object_id, layer)
            return cache[object_id]

    def _find(self, table: str, object_id: str):
        lay = self.load_layer(table)
        idx = self._index(table).get(int(object_id)) if object_id.lstrip("-").isdigit() else None
        if idx is None:
            raise KeyError(f"{self.path}: no object with id {object_id} in layer {table!r}")
        return lay, idx

    def _index(self, table: str) -> dict:
        key = ("__index__", table)
        if key not in self._objects:
            self._objects[key] = self.load_layer(table).index_of()
        return self._objects[key]

    def _rows_where(self, table: str, column: str, value: str) -> list:
        """Indices of rows of `table` whose `column` equals the id `value` (ints, floats or strings)."""
        key = ("__where__", table, column)
        if key not in self._objects:
            lay = self.load_layer(table)
            groups: dict = {}
            for i, v in enumerate(lay.column(column, self.path)):
                groups.setdefault(_as_id(v), []).append(i)
            self._objects[key] = groups
        return self._objects[key].get(value, [])

    def _baseline(self, column: str, object_id: str) -> np.ndarray | None:
        rows = self._rows_where("baseline_paths", column, object_id)
        if not rows:
            return None
        return self.load_layer("baseline_paths").geometries[rows[0]].coords

    def _build_object(self, oid: str, layer: str) -> MapObject:
        table = VECTOR_LAYERS.get(layer, layer)
        lay, i = self._find(table, oid)
        g = lay.geometries[i] if lay.geometries else Geometry("Empty", None)
        row = lay.row(i)
        poly = g.exterior if g.kind in ("Polygon", "MultiPolygon") else None
        obj = MapObject(id=oid, layer=layer, geometry=g, polygon=poly, properties=row)
        fids = lambda t, c: [str(int(self.load_layer(t).fids[j])) for j in self._rows_where(t, c, oid)]  # noqa: E731
        if layer == "LANE":
            obj.roadblock_id = _as_id(lay.column("lane_group_fid", self.path)[i])
            obj.speed_limit_mps = _as_float(row.get("speed_limit_mps"))
            obj.incoming_edge_ids = fids("lane_connectors", "entry_lane_fid")
            obj.outgoing_edge_ids = fids("lane_connectors", "exit_lane_fid")
            obj.baseline_path = self._baseline("lane_fid", oid)
        elif layer == "LANE_CONNECTOR":
            obj.roadblock_id = _as_id(lay.column("lane_group_connector_fid", self.path)[i])
            obj.speed_limit_mps = _as_float(row.get("speed_limit_mps"))
            obj.incoming_edge_ids = [x for x in [_as_id(lay.column("exit_lane_fid", self.path)[i])] if x]
            obj.outgoing_edge_ids = [x for x in [_as_id(lay.column("entry_lane_fid", self.path)[i])] if x]
            obj.intersection_id = _as_id(row.get("intersection_fid"))
            sl = row.get("traffic_light_stop_line_fids")
            obj.stop_line_ids = [s.strip() for s in str(sl).split(",") if s.strip()] if sl not in (None, "") else []
            prow = self._rows_where(LANE_CONNECTOR_POLYGON_LAYER, "lane_connector_fid", oid)
            if prow:
                obj.polygon = self.load_layer(LANE_CONNECTOR_POLYGON_LAYER).geometries[prow[0]].exterior
            obj.baseline_path = self._baseline("lane_connector_fid", oid)
        elif layer == "ROADBLOCK":
            obj.interior_edge_ids = fids("lanes_polygons", "lane_group_fid")
            obj.incoming_edge_ids = fids("lane_group_connectors", "to_lane_group_fid")
            obj.outgoing_edge_ids = fids("lane_group_connectors", "from_lane_group_fid")
        elif layer == "ROADBLOCK_CONNECTOR":
            obj.interior_edge_ids = fids("lane_connectors", "lane_group_connector_fid")
            obj.incoming_edge_ids = [x for x in [_as_id(lay.column("from_lane_group_fid", self.path)[i])] if x]
            obj.outgoing_edge_ids = [x for x in [_as_id(lay.column("to_lane_group_fid", self.path)[i])] if x]
            obj.intersection_id = _as_id(row.get("intersection_fid"))
        return obj

    def get_roadblock(self, roadblock_id: str) -> MapObject:
        """A route roadblock id (lane group or lane-group connector) -> its MapObject."""
        rid = str(roadblock_id)
        if rid.isdigit() and int(rid) in self._index("lane_groups_polygons"):
            return self.get_map_object(rid, "ROADBLOCK")
        if rid.isdigit() and int(rid) in self._index("lane_group_connectors"):
            return self.get_map_object(rid, "ROADBLOCK_CONNECTOR")
        raise KeyError(f"{self.path}: roadblock {rid} is neither a lane group nor a lane-group connector")

"""The procedural town: a grid-ish road network with junctions, its rasterised semantic map and buildings.

Geometry (world frame, x east, y north, metres; right-hand traffic):

- Nodes sit on an irregular grid; an edge is a two-lane road (one lane per direction, ``LANE_WIDTH``
  each) between neighbouring nodes. A few interior edges are removed, which makes T-junctions.
- A node with three or more roads is a *junction* (traffic light, route command); a node with two
  roads is a bend or a plain continuation (LANEFOLLOW).
- Every node owns a square of half-size ``JUNCTION_HALF`` around it; lanes run between these
  squares and connector curves cross them. Stop lines lie on the square's edge.

- Every junction arm has a zebra crossing inside the square, ``CROSSWALK_NEAR``..``CROSSWALK_FAR``
  from the node, just past the approach's stop line; pedestrians cross there (``walkers.py``).

The map is rasterised once per town at ``MAP_RES`` m/px into a uint8 CARLA-tag label map and a
textured BGR colour map; the cameras warp both (see ``render.py``). Layout ``i`` of the training
towns is :func:`build_town`; :func:`build_eval_town` is one more layout drawn from a seed no
training index reaches, held out for closed-loop evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

__all__ = [
    "TAG",
    "TAG_NAMES",
    "DIRS",
    "LANE_WIDTH",
    "JUNCTION_HALF",
    "MAP_RES",
    "CROSSWALK_NEAR",
    "CROSSWALK_FAR",
    "EVAL_TOWN_NAME",
    "Building",
    "Town",
    "build_town",
    "build_eval_town",
    "town_name",
    "light_pole_xy",
    "sign_post_xy",
]

# CARLA 0.9.10+ semantic tags (carla.CityObjectLabel); the subset the synthetic town uses.
TAG = {
    "unlabeled": 0,
    "building": 1,
    "pedestrian": 4,
    "pole": 5,
    "road_line": 6,
    "road": 7,
    "sidewalk": 8,
    "vegetation": 9,
    "vehicle": 10,
    "traffic_sign": 12,
    "sky": 13,
    "traffic_light": 18,
    "terrain": 22,
}
TAG_NAMES = {v: k for k, v in TAG.items()}
DRIVABLE_TAGS = (TAG["road"], TAG["road_line"])
_DRIVABLE = np.isin(np.arange(256), DRIVABLE_TAGS)   # tag → drivable, one lookup per point

# Direction index → unit vector: 0 east, 1 north, 2 west, 3 south (counter-clockwise order, so
# (d + 1) % 4 is a left turn and (d + 3) % 4 a right turn).
DIRS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])

LANE_WIDTH = 3.5          # m, one lane per direction
ROAD_HALF = LANE_WIDTH    # m, half width of a two-lane road
CURB_RADIUS = 6.0         # m, corner fillet radius at junctions
JUNCTION_HALF = ROAD_HALF + CURB_RADIUS  # m, half size of the square each node owns
SIDEWALK = 3.0            # m
MARGIN = 35.0             # m of terrain around the outermost roads
MAP_RES = 0.125           # m per map pixel
GRID_NODES = (5, 5)       # nodes along x, y
SPACING_M = (42.0, 62.0)  # m, range of the distance between neighbouring node rows/columns
EDGE_DROP = 0.18          # fraction of interior edges removed (T-junctions)
# Zebra crossing across every junction arm, inside the junction square: it starts 1 m past the stop
# line (which lies 0.25 m outside the square), so a car waiting at the line leaves it free.
CROSSWALK_NEAR = 6.0      # m from the node centre
CROSSWALK_FAR = 8.75      # m
EVAL_TOWN_NAME = "SynthTownEval"   # the held-out layout (build_eval_town); no training index has it
_EVAL_SEED = (0x70A1, 0xE7A1, 2)   # 3 words: never equal to a training seed [0x70A1, index]

# Base BGR colours of the colour map, per tag.
_COLORS = {
    TAG["road"]: (72, 70, 68),
    TAG["road_line"]: (215, 218, 220),
    TAG["sidewalk"]: (150, 152, 158),
    TAG["terrain"]: (70, 118, 104),
    TAG["vegetation"]: (40, 92, 44),
    TAG["building"]: (88, 96, 128),
}


@dataclass(frozen=True)
class Building:
    """An axis-aligned box standing on the ground: footprint [x0, x1] × [y0, y1] m, height m."""

    x0: float
    y0: float
    x1: float
    y1: float
    height: float
    color: tuple[int, int, int]   # BGR facade colour


@dataclass
class Town:
    """A generated town: the road graph, its buildings and the rasterised label/colour maps."""

    name: str
    nodes: np.ndarray                     # (N, 2) m, node positions
    neighbors: list[dict[int, int]]       # node → {direction index: neighbour node}
    buildings: list[Building]
    labels: np.ndarray                    # (H, W) uint8 CARLA tags, row 0 = north edge
    colors: np.ndarray                    # (H, W, 3) uint8 BGR texture
    origin: tuple[float, float]           # world (x, y) of the map's top-left corner (m)
    building_xy: np.ndarray = field(init=False)  # (B, 2) building centres, for range queries
    static_boxes: np.ndarray = field(init=False)  # (S, 4) axis-aligned x0, y0, x1, y1 m of solid static objects
    _lanes: object = field(default=None, init=False, repr=False, compare=False)  # lanes.lane_graph's cache
    _scenes: dict = field(default_factory=dict, init=False, repr=False, compare=False)  # scenery.py: quads, half maps

    def __post_init__(self) -> None:
        self.building_xy = np.array([((b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2) for b in self.buildings]).reshape(-1, 2)
        # what a car can hit that is not an actor: buildings, light poles, sign posts (CARLA's "static")
        boxes = [(b.x0, b.y0, b.x1, b.y1) for b in self.buildings]
        for node in self.junctions:
            for k in sorted(self.neighbors[node]):
                approach = (k + 2) % 4
                for (x, y), half in ((light_pole_xy(self.nodes[node], approach), 0.125),
                                     (sign_post_xy(self.nodes[node], approach), 0.06)):
                    boxes.append((x - half, y - half, x + half, y + half))
        self.static_boxes = np.array(boxes, dtype=np.float64).reshape(-1, 4)

    def is_junction(self, node: int) -> bool:
        """A node with three or more roads has a traffic light and a route command."""
        return len(self.neighbors[node]) >= 3

    def is_bend(self, node: int) -> bool:
        """A node with two roads that meet at a corner (not opposite each other): the road turns, LANEFOLLOW."""
        dirs = sorted(self.neighbors[node])
        return len(dirs) == 2 and dirs[1] - dirs[0] != 2

    def bend_approaches(self) -> list[tuple[int, int]]:
        """Every (node, direction) whose road leads into a bend, ascending: where a route starts to meet one."""
        return [(a, k) for a in range(len(self.nodes)) for k, b in sorted(self.neighbors[a].items()) if self.is_bend(b)]

    @property
    def junctions(self) -> list[int]:
        """Indices of the junction nodes, ascending."""
        return [n for n in range(len(self.nodes)) if self.is_junction(n)]

    def map_from_world(self) -> np.ndarray:
        """3×3 matrix taking homogeneous world (x, y, 1) to map pixel (u, v, 1)."""
        x0, y0 = self.origin
        return np.array([[1 / MAP_RES, 0, -x0 / MAP_RES - 0.5],
                         [0, -1 / MAP_RES, y0 / MAP_RES - 0.5],
                         [0, 0, 1]])

    def world_from_map(self) -> np.ndarray:
        """Inverse of :meth:`map_from_world`."""
        return np.linalg.inv(self.map_from_world())

    def label_at(self, xy: np.ndarray) -> np.ndarray:
        """CARLA tags of the ground under world points ``xy`` (..., 2); outside the map is terrain."""
        xy = np.asarray(xy, dtype=np.float64)
        u = np.floor((xy[..., 0] - self.origin[0]) / MAP_RES).astype(np.int64)
        v = np.floor((self.origin[1] - xy[..., 1]) / MAP_RES).astype(np.int64)
        h, w = self.labels.shape
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        out = np.full(u.shape, TAG["terrain"], dtype=np.uint8)
        out[inside] = self.labels[v[inside], u[inside]]
        return out

    def is_drivable(self, xy: np.ndarray) -> np.ndarray:
        """True where world points ``xy`` (..., 2) lie on road or road markings."""
        return _DRIVABLE[self.label_at(xy)]


def light_pole_xy(node_xy: np.ndarray, approach: int) -> tuple[float, float]:
    """World (x, y) of the pole of the light facing traffic that enters the node travelling ``approach``.

    The pole stands on the far-right corner, past the junction square (the head hangs over the lane).
    """
    d, right = DIRS[approach], -DIRS[(approach + 1) % 4]
    p = node_xy + d * (JUNCTION_HALF + 1.0) + right * (ROAD_HALF + 1.2)
    return float(p[0]), float(p[1])


def sign_post_xy(node_xy: np.ndarray, approach: int) -> tuple[float, float]:
    """World (x, y) of the sign post on the near-right corner of the approach ``approach``."""
    d, right = DIRS[approach], -DIRS[(approach + 1) % 4]
    p = node_xy - d * (JUNCTION_HALF + 3.0) + right * (ROAD_HALF + 0.9)
    return float(p[0]), float(p[1])


def town_name(index: int) -> str:
    """The name of town layout ``index`` (0-based), e.g. ``SynthTown01``."""
    return f"SynthTown{index + 1:02d}"


def _connected(n: int, edges: set[tuple[int, int]]) -> bool:
    adj: dict[int, list[int]] = {i: [] for i in range(n)}
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen, stack = {0}, [0]
    while stack:
        for m in adj[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == n


def _graph(rng: np.random.Generator) -> tuple[np.ndarray, list[dict[int, int]]]:
    nx, ny = GRID_NODES
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*SPACING_M, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*SPACING_M, ny - 1))])
    nodes = np.array([(xs[i], ys[j]) for j in range(ny) for i in range(nx)])
    edges = {(i + j * nx, i + 1 + j * nx) for j in range(ny) for i in range(nx - 1)}
    edges |= {(i + j * nx, i + (j + 1) * nx) for j in range(ny - 1) for i in range(nx)}
    interior = sorted(e for e in edges
                      if not all(nodes[k, 0] in (xs[0], xs[-1]) or nodes[k, 1] in (ys[0], ys[-1]) for k in e))
    for idx in rng.permutation(len(interior))[: int(EDGE_DROP * len(interior))]:
        a, b = interior[idx]
        trial = edges - {(a, b)}
        degree = np.bincount(np.array(sorted(trial)).ravel(), minlength=len(nodes))
        if degree[a] >= 2 and degree[b] >= 2 and _connected(len(nodes), trial):
            edges = trial
    neighbors: list[dict[int, int]] = [{} for _ in nodes]
    for a, b in edges:
        d = nodes[b] - nodes[a]
        k = int(np.argmax(DIRS @ d))
        neighbors[a][k] = b
        neighbors[b][(k + 2) % 4] = a
    return nodes, neighbors


class _Raster:
    """Draws world-space shapes into the label and colour maps."""

    def __init__(self, origin: tuple[float, float], shape: tuple[int, int]) -> None:
        self.origin = origin
        self.labels = np.full(shape, TAG["terrain"], dtype=np.uint8)

    def px(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        u = (xy[:, 0] - self.origin[0]) / MAP_RES
        v = (self.origin[1] - xy[:, 1]) / MAP_RES
        return np.round(np.stack([u, v], axis=1) * 16).astype(np.int32)  # 4 fractional bits

    def rect(self, x0: float, y0: float, x1: float, y1: float, tag: int) -> None:
        self.poly(np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]), tag)

    def poly(self, xy: np.ndarray, tag: int) -> None:
        cv2.fillPoly(self.labels, [self.px(xy)], int(tag), lineType=cv2.LINE_8, shift=4)

    def disc(self, c: np.ndarray, r: float, tag: int) -> None:
        p = self.px(c)[0]
        cv2.circle(self.labels, (int(p[0]), int(p[1])), int(round(r / MAP_RES * 16)), int(tag), -1, cv2.LINE_8, 4)

    def line(self, a: np.ndarray, b: np.ndarray, width: float, tag: int) -> None:
        d = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        n = np.array([-d[1], d[0]]) * width / 2
        self.poly(np.array([a + n, b + n, b - n, a - n]), tag)


def _draw_roads(r: _Raster, nodes: np.ndarray, neighbors: list[dict[int, int]]) -> None:
    for a, nb in enumerate(neighbors):
        for k, b in nb.items():
            if a < b:
                n = DIRS[(k + 1) % 4]
                pa, pb = nodes[a], nodes[b]
                r.poly(np.array([pa + n * ROAD_HALF, pb + n * ROAD_HALF, pb - n * ROAD_HALF, pa - n * ROAD_HALF]),
                       TAG["road"])
    for a, nb in enumerate(neighbors):
        p = nodes[a]
        r.rect(*(p - ROAD_HALF), *(p + ROAD_HALF), TAG["road"])
        for k in range(4):  # corner between direction k and k+1 when both roads exist: fillet
            if k in nb and (k + 1) % 4 in nb:
                c = p + (DIRS[k] + DIRS[(k + 1) % 4]) * JUNCTION_HALF
                corner = p + (DIRS[k] + DIRS[(k + 1) % 4]) * ROAD_HALF
                r.rect(min(corner[0], c[0]), min(corner[1], c[1]), max(corner[0], c[0]), max(corner[1], c[1]),
                       TAG["road"])
                r.disc(c, CURB_RADIUS, TAG["sidewalk"])


def _draw_markings(r: _Raster, nodes: np.ndarray, neighbors: list[dict[int, int]]) -> None:
    for a, nb in enumerate(neighbors):
        for k, b in nb.items():
            d, n = DIRS[k], DIRS[(k + 1) % 4]
            start, end = nodes[a] + d * JUNCTION_HALF, nodes[b] - d * JUNCTION_HALF
            length = float(np.linalg.norm(end - start))
            if a < b:  # dashed centre line: 3 m dash, 3 m gap
                for s in np.arange(0.0, length - 1.0, 6.0):
                    r.line(start + d * s, start + d * min(s + 3.0, length), 0.15, TAG["road_line"])
            # solid edge line of this direction's lane (right-hand traffic: lane is to the right)
            edge = -n * (ROAD_HALF - 0.3)
            r.line(start + edge, end + edge, 0.12, TAG["road_line"])
            if len(neighbors[b]) >= 3:  # stop line across the incoming lane at the junction square
                stop = nodes[b] - d * (JUNCTION_HALF + 0.25)
                r.line(stop, stop - n * (ROAD_HALF - 0.3), 0.4, TAG["road_line"])
                _draw_crosswalk(r, nodes[b], (k + 2) % 4)


def _draw_crosswalk(r: _Raster, node: np.ndarray, arm: int) -> None:
    """Zebra bars (0.5 m wide, 0.5 m apart, along the road) across arm ``arm`` of a junction."""
    d, n = DIRS[arm], DIRS[(arm + 1) % 4]
    a, b = node + d * CROSSWALK_NEAR, node + d * CROSSWALK_FAR
    for lateral in np.arange(-ROAD_HALF + 0.45, ROAD_HALF - 0.2, 1.0):
        r.line(a + n * lateral, b + n * lateral, 0.5, TAG["road_line"])


def _draw_blocks(r: _Raster, rng: np.random.Generator, xs: np.ndarray, ys: np.ndarray) -> list[Building]:
    """Sidewalks around each grid cell, then buildings or a park inside it."""
    buildings: list[Building] = []
    inset = ROAD_HALF + SIDEWALK
    r.rect(xs[0] - inset, ys[0] - inset, xs[-1] + inset, ys[-1] + inset, TAG["sidewalk"])  # outer ring too
    for j in range(len(ys) - 1):
        for i in range(len(xs) - 1):
            x0, x1, y0, y1 = xs[i], xs[i + 1], ys[j], ys[j + 1]
            r.rect(x0, y0, x1, y1, TAG["sidewalk"])
            bx0, bx1, by0, by1 = x0 + inset, x1 - inset, y0 + inset, y1 - inset
            if rng.random() < 0.25:  # park: terrain with tree clumps
                r.rect(bx0, by0, bx1, by1, TAG["terrain"])
                for _ in range(int(rng.integers(4, 10))):
                    c = np.array([rng.uniform(bx0 + 3, bx1 - 3), rng.uniform(by0 + 3, by1 - 3)])
                    r.disc(c, float(rng.uniform(1.5, 3.5)), TAG["vegetation"])
                continue
            r.rect(bx0, by0, bx1, by1, TAG["terrain"])
            # split the block into 1-3 × 1-3 buildings with small gaps
            cols = np.sort(rng.uniform(bx0, bx1, int(rng.integers(0, 3))))
            rows = np.sort(rng.uniform(by0, by1, int(rng.integers(0, 3))))
            cx = np.concatenate([[bx0], cols, [bx1]])
            cy = np.concatenate([[by0], rows, [by1]])
            for a in range(len(cx) - 1):
                for b in range(len(cy) - 1):
                    fx0, fx1, fy0, fy1 = cx[a] + 0.8, cx[a + 1] - 0.8, cy[b] + 0.8, cy[b + 1] - 0.8
                    if fx1 - fx0 < 4 or fy1 - fy0 < 4:
                        continue
                    tone = int(rng.integers(60, 170))
                    color = (tone, int(tone * rng.uniform(0.8, 1.1)), int(tone * rng.uniform(0.9, 1.4)))
                    color = tuple(int(min(c, 255)) for c in color)
                    buildings.append(Building(fx0, fy0, fx1, fy1, float(rng.uniform(6.0, 22.0)), color))
                    r.rect(fx0, fy0, fx1, fy1, TAG["building"])
    return buildings


def _texture(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Colour the label map: per-tag base colour, blotchy low-frequency tint and fine grain."""
    lut = np.zeros((256, 3), dtype=np.uint8)
    for tag, bgr in _COLORS.items():
        lut[tag] = bgr
    base = lut[labels].astype(np.int16)
    h, w = labels.shape
    coarse = rng.normal(0.0, 1.0, (h // 64 + 2, w // 64 + 2)).astype(np.float32)
    blotch = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)[..., None] * 7.0
    grain = rng.integers(-9, 10, (h, w, 1), dtype=np.int16)
    tex = base + blotch.astype(np.int16) + grain
    return np.clip(tex, 0, 255).astype(np.uint8)


@lru_cache(maxsize=4)
def build_town(index: int) -> Town:
    """Generate training town layout ``index``; the same index always gives the same town.

    Args:
        index: 0-based layout number (≥ 0); the name is :func:`town_name` of it.

    Returns:
        The town with its road graph, buildings and rasterised maps (cached per process).
    """
    if index < 0:
        raise ValueError(f"town layout index must be >= 0, got {index}")
    return _generate(np.random.default_rng([0x70A1, index]), town_name(index))


@lru_cache(maxsize=1)
def build_eval_town() -> Town:
    """The held-out evaluation layout ``EVAL_TOWN_NAME`` (closed loop; never a training layout).

    Its generator seed has three words while every training layout's has two, so no
    ``build_town(index)`` can produce it (the paper evaluates in Town02, unseen in training).
    """
    return _generate(np.random.default_rng(list(_EVAL_SEED)), EVAL_TOWN_NAME)


def _generate(rng: np.random.Generator, name: str) -> Town:
    nodes, neighbors = _graph(rng)
    xs, ys = np.unique(nodes[:, 0]), np.unique(nodes[:, 1])
    x_min, y_max = xs[0] - MARGIN, ys[-1] + MARGIN
    width = int(np.ceil((xs[-1] - xs[0] + 2 * MARGIN) / MAP_RES))
    height = int(np.ceil((ys[-1] - ys[0] + 2 * MARGIN) / MAP_RES))
    raster = _Raster((x_min, y_max), (height, width))
    buildings = _draw_blocks(raster, rng, xs, ys)
    _draw_roads(raster, nodes, neighbors)
    _draw_markings(raster, nodes, neighbors)
    colors = _texture(raster.labels, rng)
    return Town(name, nodes, neighbors, buildings, raster.labels, colors, (x_min, y_max))

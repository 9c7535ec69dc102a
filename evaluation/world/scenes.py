"""Procedural multi-room houses, fully determined by a seed (the scene's name, like a scene_id).

A :class:`Scene` is plain geometry and appearance (no OpenGL): rectangular rooms on a 2x2 to 3x3
grid, doorways between neighbouring rooms (with a lintel) or short corridors where the grid has a
gap, landmark objects of distinct kind and colour, paintings on the walls, textures drawn from
MiniWorld's whole texture set, and one randomised light. :mod:`evaluation.world.env` builds the
MiniWorld rooms from it and :mod:`evaluation.world.navgrid` its navigation grid, so collisions and
geodesic distances come from the same numbers that are rendered.

Axes are MiniWorld's: x east, y up, z south; rooms span ``[min_x, max_x] x [min_z, max_z]``.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from flowdec.errors import ConfigError

#: Every texture file of MiniWorld 2.1 (``miniworld/textures/*.png``) with the word an instruction
#: uses for a room whose walls carry it. Variants of one material share the word, so a house never
#: holds two rooms with the same word.
TEXTURES: tuple[tuple[str, str], ...] = (
    ("airduct_grate_1", "grated"),
    ("asphalt_1", "asphalt"),
    ("brick_wall_1", "brick"),
    ("cardboard_1", "cardboard"),
    ("cardboard_2", "cardboard"),
    ("cardboard_3", "cardboard"),
    ("cardboard_4", "cardboard"),
    ("ceiling_tile_noborder_1", "white tiled"),
    ("ceiling_tiles_1", "tiled"),
    ("cinder_blocks_1", "cinder block"),
    ("concrete_1", "concrete"),
    ("concrete_2", "concrete"),
    ("concrete_3", "concrete"),
    ("concrete_4", "concrete"),
    ("concrete_tiles_1", "concrete tile"),
    ("door_doom_1", "metal panel"),
    ("door_doom_2", "metal panel"),
    ("door_garage_red", "red garage"),
    ("door_garage_white", "white garage"),
    ("door_steel_brown", "brown steel"),
    ("door_steel_grey", "grey steel"),
    ("door_steel_red", "red steel"),
    ("drywall_1", "drywall"),
    ("floor_tiles_bw_1", "checkered"),
    ("floor_tiles_white", "white tile"),
    ("grass_1", "grassy"),
    ("grass_2", "grassy"),
    ("lava_1", "lava"),
    ("lava_2", "lava"),
    ("logo_mila_1", "logo"),
    ("marble_1", "marble"),
    ("marble_2", "marble"),
    ("metal_grill_1", "metal grill"),
    ("metal_grill_2", "metal grill"),
    ("picket_fence_1", "picket fence"),
    ("rock_1", "rock"),
    ("slime_1", "slime"),
    ("stucco_1", "stucco"),
    ("water_1", "water"),
    ("water_2", "water"),
    ("water_3", "water"),
    ("white_1", "white"),
    ("wood_1", "wooden"),
    ("wood_2", "wooden"),
    ("wood_planks_1", "wood plank"),
)
TEXTURE_WORDS: dict[str, str] = dict(TEXTURES)

#: MiniWorld's object colours (``miniworld.entity.COLORS``).
COLORS: tuple[str, ...] = ("blue", "green", "grey", "purple", "red", "yellow")

#: Mesh landmarks: mesh name -> (name in instructions, height in m, bounding radius per metre of
#: height as MiniWorld's MeshEnt computes it from the mesh extents).
MESHES: dict[str, tuple[str, float, float]] = {
    "office_chair": ("office chair", 1.0, 0.42272946),
    "office_desk": ("desk", 0.8, 0.58591944),
    "barrel": ("barrel", 0.9, 0.48950773),
    "cone": ("traffic cone", 0.6, 0.44863054),
    "duckie": ("rubber duck", 0.6, 0.6701033),
    "medkit": ("first aid kit", 0.45, 0.63017017),
    "potion": ("potion bottle", 0.6, 0.3600548),
    "tree_pine": ("potted pine", 1.5, 0.40043527),
    "tree": ("small tree", 1.2, 0.65681887),
}
#: Bounding radius per metre of height of the coloured ball and key meshes.
BALL_RADIUS_PER_M: float = 0.7085392
KEY_RADIUS_PER_M: float = 1.2259111

#: Edge indices of a rectangular MiniWorld room (``add_rect_room``'s outline order).
EAST, NORTH, WEST, SOUTH = 0, 1, 2, 3


@dataclass(frozen=True)
class HouseConfig:
    """Ranges the house generator draws from. Lengths in metres.

    The defaults give houses of 4-9 rooms (3.5-6 m each) of up to ~20 x 20 m, so a 3 m success
    radius (VLN-CE's) covers a small part of the house (see docs in :mod:`evaluation.world`).
    """

    grid: tuple[int, int] = (2, 3)
    rooms: tuple[int, int] = (4, 9)
    room_size: tuple[float, float] = (3.5, 6.0)
    corridor_prob: float = 0.3
    corridor_length: tuple[float, float] = (1.5, 3.0)
    extra_door_prob: float = 0.25
    door_width: tuple[float, float] = (1.0, 1.6)
    door_height: float = 2.2
    wall_height: tuple[float, float] = (2.6, 3.0)
    objects_per_room: tuple[int, int] = (1, 3)
    paintings_per_room: tuple[int, int] = (0, 2)
    agent_radius: float = 0.25
    light_intensity: tuple[float, float] = (0.5, 0.85)
    light_ambient: tuple[float, float] = (0.3, 0.5)

    def __post_init__(self) -> None:
        for name in (
            "grid",
            "rooms",
            "room_size",
            "corridor_length",
            "door_width",
            "wall_height",
            "objects_per_room",
            "paintings_per_room",
            "light_intensity",
            "light_ambient",
        ):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"HouseConfig.{name} must be (low, high), got {(lo, hi)}")
        if self.grid[0] < 1 or self.grid[1] > 4:
            raise ConfigError(f"HouseConfig.grid must lie in 1..4, got {self.grid}")
        if self.rooms[0] < 1:
            raise ConfigError(f"HouseConfig.rooms must be >= 1, got {self.rooms}")
        if self.door_width[0] < 2 * self.agent_radius + 0.2:
            raise ConfigError(
                f"doors of {self.door_width[0]} m are too narrow for agent radius "
                f"{self.agent_radius} m"
            )


@dataclass(frozen=True)
class Portal:
    """An opening in one wall of a room: ``edge`` (EAST/NORTH/WEST/SOUTH), extent [lo, hi] along
    the wall's axis (z for east/west walls, x for north/south walls), open up to ``height``."""

    edge: int
    lo: float
    hi: float
    height: float


@dataclass(frozen=True)
class RoomSpec:
    """A rectangular room (or corridor) with its textures and openings."""

    index: int
    min_x: float
    max_x: float
    min_z: float
    max_z: float
    wall_height: float
    wall_tex: str
    floor_tex: str
    ceil_tex: str
    portals: tuple[Portal, ...]
    is_corridor: bool = False
    grid_cell: tuple[int, int] | None = None

    @property
    def name(self) -> str:
        """The room's word in instructions ("brick", "wooden"); corridors are "hallway"."""
        return "hallway" if self.is_corridor else TEXTURE_WORDS[self.wall_tex]

    @property
    def center(self) -> tuple[float, float]:
        return ((self.min_x + self.max_x) / 2, (self.min_z + self.max_z) / 2)

    def contains(self, x: float, z: float) -> bool:
        return self.min_x <= x <= self.max_x and self.min_z <= z <= self.max_z

    def wall_segments(self) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        """Collidable wall pieces ((x0, z0), (x1, z1)): each wall minus its openings."""
        segs = []
        walls = {
            EAST: ("z", self.max_x, self.min_z, self.max_z),
            WEST: ("z", self.min_x, self.min_z, self.max_z),
            NORTH: ("x", self.min_z, self.min_x, self.max_x),
            SOUTH: ("x", self.max_z, self.min_x, self.max_x),
        }
        for edge, (axis, fixed, lo, hi) in walls.items():
            cuts = sorted((p.lo, p.hi) for p in self.portals if p.edge == edge)
            start = lo
            pieces = []
            for c_lo, c_hi in cuts:
                pieces.append((start, c_lo))
                start = c_hi
            pieces.append((start, hi))
            for a, b in pieces:
                if b - a <= 1e-9:
                    continue
                if axis == "z":
                    segs.append(((fixed, a), (fixed, b)))
                else:
                    segs.append(((a, fixed), (b, fixed)))
        return segs


@dataclass(frozen=True)
class ObjectSpec:
    """A landmark: ``kind`` is "box", "ball", "key" or a mesh name of :data:`MESHES`."""

    kind: str
    color: str | None
    position: tuple[float, float]
    direction: float
    size: float
    radius: float
    room: int

    @property
    def name(self) -> str:
        """The object's words in instructions ("red box", "office chair"), unique in a house."""
        if self.kind in ("box", "ball", "key"):
            return f"{self.color} {self.kind}"
        return MESHES[self.kind][0]


@dataclass(frozen=True)
class PaintingSpec:
    """A portrait on a wall (decoration; no collision). ``direction`` faces into the room."""

    texture: str
    position: tuple[float, float, float]
    direction: float
    width: float


@dataclass(frozen=True)
class Lighting:
    """MiniWorld's single light: position (x, y, z), diffuse and ambient RGB."""

    position: tuple[float, float, float]
    color: tuple[float, float, float]
    ambient: tuple[float, float, float]


@dataclass(frozen=True)
class Scene:
    """A generated house. ``scene_id`` is "house-%05d" of ``seed``."""

    scene_id: str
    seed: int
    rooms: tuple[RoomSpec, ...]
    objects: tuple[ObjectSpec, ...]
    paintings: tuple[PaintingSpec, ...]
    lighting: Lighting
    config: HouseConfig = field(default_factory=HouseConfig)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(min_x, max_x, min_z, max_z) of all rooms."""
        return (
            min(r.min_x for r in self.rooms),
            max(r.max_x for r in self.rooms),
            min(r.min_z for r in self.rooms),
            max(r.max_z for r in self.rooms),
        )

    def wall_segments(self) -> np.ndarray:
        """All collidable wall segments, shape (S, 2, 2) as ((x0, z0), (x1, z1))."""
        segs = [s for r in self.rooms for s in r.wall_segments()]
        return np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2)

    def object_circles(self) -> np.ndarray:
        """Collision circles of the objects, shape (C, 3) as (x, z, radius)."""
        circles = [(o.position[0], o.position[1], o.radius) for o in self.objects]
        return np.asarray(circles, dtype=np.float64).reshape(-1, 3)

    def room_at(self, x: float, z: float) -> RoomSpec | None:
        """The room containing (x, z) (rooms first, then corridors), or None outside."""
        for room in sorted(self.rooms, key=lambda r: r.is_corridor):
            if room.contains(x, z):
                return room
        return None


SCENE_PREFIX = "house-"
_SCENE_RE = re.compile(r"^(?:.*/)?house-(\d+)(?:\.\w+)?$")


def scene_id_for_seed(seed: int) -> str:
    """The scene name of a seed: 42 -> "house-00042"."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"scene seed must be a non-negative int, got {seed!r}")
    return f"{SCENE_PREFIX}{int(seed):05d}"


def seed_from_scene_id(scene_id: str) -> int:
    """Inverse of :func:`scene_id_for_seed` ("house-00042" -> 42)."""
    match = _SCENE_RE.match(str(scene_id))
    if match is None:
        raise ConfigError(
            f"scene_id {scene_id!r} is not a generated house (expected 'house-NNNNN'); real "
            "VLN-CE scenes (mp3d/...) need Habitat, which the embedded world does not have"
        )
    return int(match.group(1))


@functools.cache
def portrait_textures() -> tuple[str, ...]:
    """Names of MiniWorld's portrait textures ("portraits/<stem>"), sorted."""
    spec = importlib.util.find_spec("miniworld")
    if spec is None or not spec.submodule_search_locations:
        return ()
    folder = os.path.join(list(spec.submodule_search_locations)[0], "textures", "portraits")
    if not os.path.isdir(folder):
        return ()
    return tuple(sorted(f"portraits/{f[:-4]}" for f in os.listdir(folder) if f.endswith(".png")))


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _spanning_tree(rng: np.random.Generator, nx: int, nz: int) -> set[frozenset]:
    """Random spanning tree (randomised Prim) over the nx x nz grid of cells."""
    start = (int(rng.integers(nx)), int(rng.integers(nz)))
    seen = {start}
    frontier = []
    edges: set[frozenset] = set()

    def push(cell):
        i, j = cell
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (i + di, j + dj)
            if 0 <= n[0] < nx and 0 <= n[1] < nz:
                frontier.append((cell, n))

    push(start)
    while frontier:
        a, b = frontier.pop(int(rng.integers(len(frontier))))
        if b in seen:
            continue
        seen.add(b)
        edges.add(frozenset((a, b)))
        push(b)
    return edges


def generate_scene(scene: int | str, config: HouseConfig | None = None) -> Scene:
    """The house named by ``scene`` (a seed or "house-NNNNN"); the same name gives the same house.

    Raises:
        ConfigError: the name is not a generated house, or no valid house came out of the seed.
    """
    config = config or HouseConfig()
    seed = seed_from_scene_id(scene) if isinstance(scene, str) else int(scene)
    return _generate_scene_cached(seed, config)


@functools.lru_cache(maxsize=256)
def _generate_scene_cached(seed: int, config: HouseConfig) -> Scene:
    scene_id = scene_id_for_seed(seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x400E]))
    for _attempt in range(50):
        scene = _try_generate(rng, seed, scene_id, config)
        if scene is not None:
            return scene
    raise ConfigError(f"could not generate a connected house for {scene_id} with {config}")


def _try_generate(rng, seed, scene_id, config) -> Scene | None:
    nx = int(rng.integers(config.grid[0], config.grid[1] + 1))
    nz = int(rng.integers(config.grid[0], config.grid[1] + 1))
    widths = rng.uniform(*config.room_size, size=nx)
    depths = rng.uniform(*config.room_size, size=nz)

    def gaps(n):
        out = []
        for _ in range(n - 1):
            corridor = rng.random() < config.corridor_prob
            out.append(_uniform(rng, config.corridor_length) if corridor else 0.0)
        return out

    gap_x, gap_z = gaps(nx), gaps(nz)
    xs = np.concatenate([[0.0], np.cumsum(widths[:-1] + np.asarray(gap_x))])
    zs = np.concatenate([[0.0], np.cumsum(depths[:-1] + np.asarray(gap_z))])
    wall_height = _uniform(rng, config.wall_height)

    tree = _spanning_tree(rng, nx, nz)
    kept = {(i, j) for i in range(nx) for j in range(nz)}
    hi_rooms = min(config.rooms[1], nx * nz)
    lo_rooms = min(config.rooms[0], hi_rooms)
    target = int(rng.integers(lo_rooms, hi_rooms + 1))
    while len(kept) > target:
        degree = {c: 0 for c in kept}
        for e in tree:
            a, b = tuple(e)
            if a in kept and b in kept:
                degree[a] += 1
                degree[b] += 1
        leaves = sorted(c for c, d in degree.items() if d <= 1)
        kept.discard(leaves[int(rng.integers(len(leaves)))])
    links = sorted(tuple(sorted(e)) for e in tree if set(e) <= kept)
    for i, j in sorted(kept):
        for n in ((i + 1, j), (i, j + 1)):
            if n in kept and (min((i, j), n), max((i, j), n)) not in links:
                if rng.random() < config.extra_door_prob:
                    links.append(((i, j), n))

    # textures: distinct wall words per house
    words = sorted(set(TEXTURE_WORDS.values()))
    order = rng.permutation(len(words))
    cells = sorted(kept)
    stems = [t for t, _ in TEXTURES]
    wall_of = {}
    for k, cell in enumerate(cells):
        word = words[order[k % len(words)]]
        options = [t for t, w in TEXTURES if w == word]
        wall_of[cell] = options[int(rng.integers(len(options)))]
    floor_of = {c: stems[int(rng.integers(len(stems)))] for c in cells}
    ceil_of = {c: stems[int(rng.integers(len(stems)))] for c in cells}
    hall_tex = (
        stems[int(rng.integers(len(stems)))],
        stems[int(rng.integers(len(stems)))],
        stems[int(rng.integers(len(stems)))],
    )

    portals: dict[object, list[Portal]] = {c: [] for c in cells}
    corridors = []
    dh = config.door_height
    for a, b in links:
        (i, j), (i2, j2) = a, b
        width = _uniform(rng, config.door_width)
        if i2 == i + 1:  # east-west neighbours: door along z
            z0, z1 = zs[j], zs[j] + depths[j]
            lo = _uniform(rng, (z0 + 0.3, z1 - 0.3 - width))
            hi = lo + width
            portals[a].append(Portal(EAST, lo, hi, dh))
            portals[b].append(Portal(WEST, lo, hi, dh))
            if gap_x[i] > 0:
                x0, x1 = xs[i] + widths[i], xs[i2]
                corridors.append(
                    (x0, x1, lo, hi, (Portal(WEST, lo, hi, dh), Portal(EAST, lo, hi, dh)))
                )
        else:  # north-south neighbours: door along x
            x0, x1 = xs[i], xs[i] + widths[i]
            lo = _uniform(rng, (x0 + 0.3, x1 - 0.3 - width))
            hi = lo + width
            portals[a].append(Portal(SOUTH, lo, hi, dh))
            portals[b].append(Portal(NORTH, lo, hi, dh))
            if gap_z[j] > 0:
                z0, z1 = zs[j] + depths[j], zs[j2]
                corridors.append(
                    (lo, hi, z0, z1, (Portal(NORTH, lo, hi, dh), Portal(SOUTH, lo, hi, dh)))
                )

    rooms = []
    for cell in cells:
        i, j = cell
        rooms.append(
            RoomSpec(
                index=len(rooms),
                min_x=float(xs[i]),
                max_x=float(xs[i] + widths[i]),
                min_z=float(zs[j]),
                max_z=float(zs[j] + depths[j]),
                wall_height=wall_height,
                wall_tex=wall_of[cell],
                floor_tex=floor_of[cell],
                ceil_tex=ceil_of[cell],
                portals=tuple(portals[cell]),
                grid_cell=cell,
            )
        )
    for x0, x1, z0, z1, ports in corridors:
        rooms.append(
            RoomSpec(
                index=len(rooms),
                min_x=float(x0),
                max_x=float(x1),
                min_z=float(z0),
                max_z=float(z1),
                wall_height=wall_height,
                wall_tex=hall_tex[0],
                floor_tex=hall_tex[1],
                ceil_tex=hall_tex[2],
                portals=ports,
                is_corridor=True,
            )
        )

    objects = _place_objects(rng, rooms, config)
    if objects is None:
        return None
    paintings = _place_paintings(rng, rooms, config)
    lo_x, hi_x = min(r.min_x for r in rooms), max(r.max_x for r in rooms)
    lo_z, hi_z = min(r.min_z for r in rooms), max(r.max_z for r in rooms)
    intensity = _uniform(rng, config.light_intensity)
    tint = rng.uniform(0.85, 1.0, size=3)
    ambient = _uniform(rng, config.light_ambient)
    lighting = Lighting(
        position=(
            _uniform(rng, (lo_x, hi_x)),
            _uniform(rng, (3.0, 8.0)),
            _uniform(rng, (lo_z, hi_z)),
        ),
        color=tuple(float(v) for v in np.clip(intensity * tint, 0, 1)),
        ambient=(ambient, ambient, ambient),
    )
    scene = Scene(scene_id, seed, tuple(rooms), tuple(objects), tuple(paintings), lighting, config)
    from evaluation.world.navgrid import NavGrid  # local: navgrid imports this module

    grid = NavGrid(scene)
    if not grid.is_connected() or not all(grid.has_goal_cell(o) for o in objects):
        return None
    return scene


def _portal_points(room: RoomSpec) -> list[tuple[float, float]]:
    pts = []
    for p in room.portals:
        mid = (p.lo + p.hi) / 2
        pts.append(
            {
                EAST: (room.max_x, mid),
                WEST: (room.min_x, mid),
                NORTH: (mid, room.min_z),
                SOUTH: (mid, room.max_z),
            }[p.edge]
        )
    return pts


def _catalogue() -> list[tuple[str, str | None]]:
    items: list[tuple[str, str | None]] = []
    for kind in ("box", "ball", "key"):
        items += [(kind, c) for c in COLORS]
    items += [(m, None) for m in MESHES]
    return items


def _object_size(rng, kind: str) -> tuple[float, float]:
    """(size, bounding radius) of a landmark kind; size is the box edge or the mesh height."""
    if kind == "box":
        size = _uniform(rng, (0.5, 0.9))
        return size, math.sqrt(2.0) * size / 2
    if kind == "ball":
        size = _uniform(rng, (0.45, 0.7))
        return size, BALL_RADIUS_PER_M * size
    if kind == "key":
        return 0.5, KEY_RADIUS_PER_M * 0.5
    _, height, per_m = MESHES[kind]
    return height, per_m * height


def _place_objects(rng, rooms, config) -> list[ObjectSpec] | None:
    catalogue = _catalogue()
    pick = list(rng.permutation(len(catalogue)))
    objects: list[ObjectSpec] = []
    clear = 2 * config.agent_radius + 0.3
    for room in rooms:
        if room.is_corridor:
            continue
        n = int(rng.integers(config.objects_per_room[0], config.objects_per_room[1] + 1))
        doors = _portal_points(room)
        for _ in range(n):
            if not pick:
                break
            kind, color = catalogue[pick.pop()]
            size, radius = _object_size(rng, kind)
            for _try in range(40):
                x = _uniform(rng, (room.min_x + radius + 0.05, room.max_x - radius - 0.05))
                z = _uniform(rng, (room.min_z + radius + 0.05, room.max_z - radius - 0.05))
                if any(
                    math.hypot(x - dx, z - dz) < radius + config.agent_radius + 1.0
                    for dx, dz in doors
                ):
                    continue
                if any(
                    math.hypot(x - o.position[0], z - o.position[1]) < radius + o.radius + clear
                    for o in objects
                    if o.room == room.index
                ):
                    continue
                direction = _uniform(rng, (-math.pi, math.pi))
                objects.append(ObjectSpec(kind, color, (x, z), direction, size, radius, room.index))
                break
    if not objects:
        return None
    return objects


def _place_paintings(rng, rooms, config) -> list[PaintingSpec]:
    textures = portrait_textures()
    if not textures:
        return []
    out = []
    for room in rooms:
        if room.is_corridor:
            continue
        n = int(rng.integers(config.paintings_per_room[0], config.paintings_per_room[1] + 1))
        for _ in range(n):
            width = _uniform(rng, (0.6, 1.0))
            edge = int(rng.integers(4))
            if edge in (EAST, WEST):
                lo, hi = room.min_z, room.max_z
            else:
                lo, hi = room.min_x, room.max_x
            c = _uniform(rng, (lo + width, hi - width))
            blocked = any(
                p.edge == edge and p.lo - width / 2 - 0.2 < c < p.hi + width / 2 + 0.2
                for p in room.portals
            )
            if blocked:
                continue
            # the frame's front faces +x rotated by direction; place it on the wall, facing in
            pos, direction = {
                EAST: ((room.max_x, c), math.pi),
                WEST: ((room.min_x, c), 0.0),
                NORTH: ((c, room.min_z), -math.pi / 2),
                SOUTH: ((c, room.max_z), math.pi / 2),
            }[edge]
            tex = textures[int(rng.integers(len(textures)))]
            out.append(PaintingSpec(tex, (pos[0], 1.55, pos[1]), direction, width))
    return out

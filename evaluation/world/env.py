"""VLNEnv: VLN-CE's task (R2R-CE motion, STOP, RGB-D and pose) in a generated MiniWorld house.

Motion (exactly R2R-CE, no noise): FORWARD_25 moves 0.25 m along the heading, a turn rotates by
the env's turn unit (15 degrees, or 30 for RxR-CE / NaVid). The pose is kept by this class (the
heading as the start yaw plus an integer number of degrees, so 24 turns of 15 degrees come back to
the start exactly) and handed to MiniWorld for rendering; MiniWorld's own ``step`` is not used.

Collision rule: a forward step whose end position is blocked (the agent disc of radius 0.25 m
would overlap a wall or an object's bounding circle, :func:`evaluation.world.navgrid.collides`)
leaves the agent where it was; the step still counts and ``env.collided`` is True (habitat-sim
with sliding off). Turns are never blocked.

Camera: eye height 1.25 m (habitat's RGB sensor in VLN-CE), square frames with a 90 degree field
of view (VLN-CE's HFOV), no pitch. ``obs["depth"]`` is z-depth (distance along the optical axis) in
metres, linearised from MiniWorld's 16-bit depth buffer with near/far planes 0.1/50 m (quantisation
~1.5e-4 z^2 m, i.e. 4 mm at 5 m). ``obs["pose"]`` is the 4x4 camera-to-world matrix in OpenCV's
camera convention (x right, y down, z forward) and ``env.intrinsics`` the matching pinhole K
(pixel centres at integer coordinates: cx = (W - 1) / 2).

World axes are MiniWorld's and habitat's: y up, right-handed. Heading 0 faces -z and positive
headings turn left (habitat's yaw, as in ``start_rotation``).
"""

from __future__ import annotations

import functools
import math
import os
from collections import OrderedDict

import numpy as np

from evaluation.world.episodes import Episode
from evaluation.world.navgrid import DistanceField, NavGrid
from evaluation.world.scenes import (
    EAST,
    MESHES,
    TEXTURES,
    WEST,
    HouseConfig,
    Scene,
    generate_scene,
    portrait_textures,
)
from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.errors import ConfigError, FlowDecError

#: Camera eye height above the floor in metres (VLN-CE's RGB sensor).
CAMERA_HEIGHT_M: float = 1.25
#: Field of view of the square frames in degrees (VLN-CE's HFOV).
FOV_DEG: float = 90.0
#: Depth-buffer clip planes in metres.
NEAR_M, FAR_M = 0.1, 50.0
#: Episode step cap (VLN-CE's ENVIRONMENT.MAX_EPISODE_STEPS).
MAX_STEPS: int = 500


class EpisodeStateError(FlowDecError, RuntimeError):
    """step() before reset(), or after the episode is over."""


def _import_miniworld():
    """Import MiniWorld headless (EGL, no X server); the two settings must precede the import."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyglet

    pyglet.options["headless"] = True
    import miniworld.miniworld
    import miniworld.opengl

    return miniworld


class _GLTexture:
    """The fields of a pyglet texture that MiniWorld uses (target, id, width, height)."""

    def __init__(self, target: int, tex_id: int, width: int, height: int):
        self.target, self.id, self.width, self.height = target, tex_id, width, height


def _fast_texture_load(cls, tex_path: str) -> _GLTexture:
    """MiniWorld's ``Texture.load`` with the PNG decoded by OpenCV: the same texture (RGB,
    mipmapped, trilinear) in milliseconds instead of pyglet's pure-Python pixel conversion
    (~4 s per 512x512 texture)."""
    from ctypes import POINTER, byref

    import cv2
    from pyglet import gl

    img = cv2.imread(tex_path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ConfigError(f"cannot read texture {tex_path}")
    code = {2: cv2.COLOR_GRAY2RGBA, 3: cv2.COLOR_BGR2RGBA, 4: cv2.COLOR_BGRA2RGBA}
    img = cv2.cvtColor(img, code[img.shape[2] if img.ndim == 3 else 2])
    img = np.ascontiguousarray(img[::-1])  # OpenGL rows start at the bottom, as pyglet's
    h, w = img.shape[:2]
    tex_id = gl.GLuint(0)
    gl.glGenTextures(1, byref(tex_id))
    gl.glEnable(gl.GL_TEXTURE_2D)
    gl.glBindTexture(gl.GL_TEXTURE_2D, tex_id.value)
    gl.glTexImage2D(
        gl.GL_TEXTURE_2D,
        0,
        gl.GL_RGB,
        w,
        h,
        0,
        gl.GL_RGBA,
        gl.GL_UNSIGNED_BYTE,
        img.ctypes.data_as(POINTER(gl.GLubyte)),
    )
    gl.glHint(gl.GL_GENERATE_MIPMAP_HINT, gl.GL_NICEST)
    gl.glGenerateMipmap(gl.GL_TEXTURE_2D)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_LINEAR)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_LINEAR_MIPMAP_LINEAR)
    gl.glBindTexture(gl.GL_TEXTURE_2D, 0)
    return _GLTexture(gl.GL_TEXTURE_2D, tex_id.value, w, h)


@functools.cache
def _register_textures() -> None:
    """Make every texture file loadable by its own stem (MiniWorld looks up "<name>_<k>.png")
    and load textures with OpenCV (see :func:`_fast_texture_load`)."""
    miniworld = _import_miniworld()
    folder = os.path.join(os.path.dirname(miniworld.__file__), "textures")
    tex = miniworld.opengl.Texture
    tex.load = classmethod(_fast_texture_load)
    for stem, _ in TEXTURES:
        path = os.path.join(folder, stem + ".png")
        if not os.path.exists(path):
            raise ConfigError(f"MiniWorld texture {path} is missing (miniworld version?)")
        tex.tex_paths[stem] = [path]
    for name in portrait_textures():
        tex.tex_paths[name] = [os.path.join(folder, name + ".png")]


@functools.cache
def _world_class():
    """The MiniWorldEnv subclass that builds a :class:`Scene` (defined lazily: OpenGL import)."""
    _import_miniworld()
    from miniworld.entity import Box, ImageFrame, MeshEnt
    from miniworld.miniworld import MiniWorldEnv
    from miniworld.params import DEFAULT_PARAMS
    from pyglet.gl import (
        GL_COLOR_BUFFER_BIT,
        GL_DEPTH_BUFFER_BIT,
        GL_MODELVIEW,
        GL_PROJECTION,
        glClear,
        glClearColor,
        glClearDepth,
        glLoadIdentity,
        glMatrixMode,
        gluLookAt,
        gluPerspective,
    )

    class StaticBox(Box):
        @property
        def is_static(self):  # compiled into the display list with the rooms
            return True

    class HouseWorld(MiniWorldEnv):
        """A generated house in MiniWorld. ``set_scene`` rebuilds; ``set_pose`` moves the agent."""

        def __init__(
            self, scene: Scene, width: int, height: int, fov_deg: float, camera_height: float
        ):
            self._scene = scene
            self._fov = fov_deg
            self._cam_h = camera_height
            super().__init__(
                max_episode_steps=2**31 - 1,
                obs_width=width,
                obs_height=height,
                window_width=16,
                window_height=16,
                params=self._params_for(scene),
                domain_rand=False,
            )

        def _params_for(self, scene: Scene):
            p = DEFAULT_PARAMS.no_random()
            # R2R-CE motion for MiniWorld's own step (unused here, kept consistent)
            p.set("forward_step", 0.25)
            p.set("forward_drift", 0.0)
            p.set("turn_step", 15.0)
            p.set("cam_height", float(self._cam_h))
            p.set("cam_fov_y", float(self._fov))
            p.set("cam_pitch", 0.0)
            p.set("cam_fwd_disp", 0.0)
            light = scene.lighting
            p.set("light_pos", list(light.position))
            p.set("light_color", list(light.color))
            p.set("light_ambient", list(light.ambient))
            p.set("obj_color_bias", [0.0, 0.0, 0.0])
            return p

        def set_scene(self, scene: Scene) -> None:
            self._scene = scene
            self.params = self._params_for(scene)
            self.reset()

        def set_pose(self, x: float, z: float, miniworld_dir: float) -> None:
            self.agent.pos = np.array([x, 0.0, z])
            self.agent.dir = miniworld_dir

        def _gen_world(self):
            scene = self._scene
            for spec in scene.rooms:
                room = self.add_rect_room(
                    spec.min_x,
                    spec.max_x,
                    spec.min_z,
                    spec.max_z,
                    wall_height=spec.wall_height,
                    wall_tex=spec.wall_tex,
                    floor_tex=spec.floor_tex,
                    ceil_tex=spec.ceil_tex,
                )
                for p in spec.portals:
                    if p.edge in (EAST, WEST):
                        room.add_portal(p.edge, min_z=p.lo, max_z=p.hi, max_y=p.height)
                    else:
                        room.add_portal(p.edge, min_x=p.lo, max_x=p.hi, max_y=p.height)
            for o in scene.objects:
                if o.kind == "box":
                    ent = StaticBox(o.color, size=o.size)
                elif o.kind in ("ball", "key"):
                    ent = MeshEnt(f"{o.kind}_{o.color}", height=o.size, static=True)
                elif o.kind in MESHES:
                    ent = MeshEnt(o.kind, height=o.size, static=True)
                else:
                    raise ConfigError(f"unknown object kind {o.kind!r} in {scene.scene_id}")
                self.place_entity(
                    ent, pos=np.array([o.position[0], 0.0, o.position[1]]), dir=o.direction
                )
            for p in scene.paintings:
                self.entities.append(
                    ImageFrame(
                        pos=np.array(p.position), dir=p.direction, tex_name=p.texture, width=p.width
                    )
                )
            self.agent.radius = scene.config.agent_radius
            x, z = scene.rooms[0].center
            # placed as an entity so that MiniWorld applies the camera params to it
            self.place_agent(pos=np.array([x, 0.0, z]), dir=0.0)

        def render_obs(self, frame_buffer=None):
            """The agent's view, with this world's near/far planes (depth stays readable)."""
            fb = self.obs_fb if frame_buffer is None else frame_buffer
            self.shadow_window.switch_to()
            fb.bind()
            glClearColor(*self.sky_color, 1.0)
            glClearDepth(1.0)
            glClear(GL_COLOR_BUFFER_BIT | GL_DEPTH_BUFFER_BIT)
            glMatrixMode(GL_PROJECTION)
            glLoadIdentity()
            gluPerspective(self.agent.cam_fov_y, fb.width / float(fb.height), NEAR_M, FAR_M)
            glMatrixMode(GL_MODELVIEW)
            glLoadIdentity()
            eye = self.agent.cam_pos
            gluLookAt(*eye, *(eye + self.agent.cam_dir), 0, 1.0, 0.0)
            return self._render_world(fb, render_agent=False)

        def read_depth(self) -> np.ndarray:
            """(H, W) float32 z-depth of the last render_obs, in metres."""
            return self.obs_fb.get_depth_map(NEAR_M, FAR_M)[:, :, 0].astype(np.float32)

        def close_all(self) -> None:
            self.close()
            self.shadow_window.close()

    return HouseWorld


def forward_vector(heading: float) -> np.ndarray:
    """(x, z) unit vector the agent faces at ``heading`` (0 faces -z, left positive)."""
    return np.array([-math.sin(heading), -math.cos(heading)])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class VLNEnv:
    """VLN-CE's task in the embedded MiniWorld houses.

    Args:
        frame_size: side of the square RGB and depth frames (128 default, 224 like NaVid).
        turn_unit: degrees per turn action, 15 (R2R-CE) or 30 (RxR-CE, NaVid).
        max_steps: actions (STOP included) after which the episode ends without a stop.
        fov_deg: field of view of the camera in degrees.
        camera_height: eye height above the floor in metres.
        render_depth: read the depth buffer each step (``obs["depth"]`` is None when False).
        house_config: generator ranges for the houses named by episodes' scene ids.
    """

    def __init__(
        self,
        frame_size: int = 128,
        turn_unit: int = 15,
        max_steps: int = MAX_STEPS,
        *,
        fov_deg: float = FOV_DEG,
        camera_height: float = CAMERA_HEIGHT_M,
        render_depth: bool = True,
        house_config: HouseConfig | None = None,
    ):
        if not isinstance(frame_size, (int, np.integer)) or not 8 <= frame_size <= 2048:
            raise ConfigError(f"frame_size must be an int in 8..2048, got {frame_size!r}")
        if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ConfigError(f"max_steps must be a positive int, got {max_steps!r}")
        if not 10.0 <= fov_deg <= 150.0:
            raise ConfigError(f"fov_deg must lie in 10..150, got {fov_deg}")
        if not 0.2 <= camera_height <= 2.5:
            raise ConfigError(f"camera_height must lie in 0.2..2.5 m, got {camera_height}")
        self.frame_size = int(frame_size)
        self.turn_unit = check_turn_unit(turn_unit)
        self.max_steps = int(max_steps)
        self.fov_deg = float(fov_deg)
        self.camera_height = float(camera_height)
        self.render_depth = bool(render_depth)
        self.house_config = house_config or HouseConfig()
        f = (self.frame_size / 2) / math.tan(math.radians(self.fov_deg) / 2)
        c = (self.frame_size - 1) / 2
        self.intrinsics = np.array([[f, 0, c], [0, f, c], [0, 0, 1]], dtype=np.float64)
        self._world = None
        self._grids: OrderedDict[str, NavGrid] = OrderedDict()
        self._fields: OrderedDict[str, DistanceField] = OrderedDict()
        self.scene: Scene | None = None
        self.episode: Episode | None = None
        self._pos = np.zeros(2)
        self._heading0 = 0.0
        self._turned_deg = 0
        self.steps = 0
        self.collided = False
        self.called_stop = False
        self.episode_over = True
        self.path: list[np.ndarray] = []
        self._last_obs: dict | None = None

    # --- scene and grid ---------------------------------------------------------------
    def navgrid(self, scene_id: str | None = None) -> NavGrid:
        """The navigation grid of a scene (the current one by default), cached."""
        scene_id = scene_id or (self.scene.scene_id if self.scene else None)
        if scene_id is None:
            raise EpisodeStateError("no scene yet: call reset(episode) first")
        if scene_id not in self._grids:
            self._grids[scene_id] = NavGrid(generate_scene(scene_id, self.house_config))
            while len(self._grids) > 32:
                self._grids.popitem(last=False)
        self._grids.move_to_end(scene_id)
        return self._grids[scene_id]

    def _field_for(self, episode: Episode, loose: bool = False) -> DistanceField:
        """The goal's distance field, cached; ``loose`` on a grid without the clearance margin
        (the agent disc alone, the collision rule itself), for positions the agent reached that
        the navigable grid does not cover: pockets behind furniture whose way in is narrower
        than the margin allows."""
        key = f"{episode.scene_id}|{episode.goal_position}" + ("|loose" if loose else "")
        if key not in self._fields:
            goal = np.array([episode.goal_position[0], episode.goal_position[2]])
            grid = self.navgrid(episode.scene_id)
            if loose:
                grid = NavGrid(grid.scene, clearance=0.0)
            self._fields[key] = grid.distance_field(goal)
            while len(self._fields) > 256:
                self._fields.popitem(last=False)
        self._fields.move_to_end(key)
        return self._fields[key]

    @property
    def distance_field(self) -> DistanceField:
        """Geodesic distance field to the current episode's goal."""
        if self.episode is None:
            raise EpisodeStateError("no episode yet: call reset(episode) first")
        return self._field_for(self.episode)

    # --- pose ---------------------------------------------------------------------------
    @property
    def position(self) -> np.ndarray:
        """(3,) agent position (x, y, z) on the floor."""
        return np.array([self._pos[0], 0.0, self._pos[1]])

    @property
    def heading(self) -> float:
        """Yaw in radians in (-pi, pi]: 0 faces -z, positive is to the left (habitat's)."""
        return _wrap(self._heading0 + math.radians(self._turned_deg))

    @property
    def pose(self) -> np.ndarray:
        """4x4 float64 camera-to-world matrix, OpenCV camera axes (x right, y down, z forward)."""
        h = self.heading
        fwd = np.array([-math.sin(h), 0.0, -math.cos(h)])
        right = np.array([math.cos(h), 0.0, -math.sin(h)])
        down = np.array([0.0, -1.0, 0.0])
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2] = right, down, fwd
        m[:3, 3] = [self._pos[0], self.camera_height, self._pos[1]]
        return m

    def geodesic_distance(self, position=None) -> float:
        """Geodesic distance in metres from ``position`` ((x, y, z); the agent's by default) to
        the current episode's goal; inf when unreachable.

        The distance is the navigable grid's (with its clearance margin). A position the agent can
        stand on but that grid does not reach (a pocket behind furniture: 99 cells of
        house-10014) is measured on the agent's own collision grid instead, without the margin.
        """
        if position is None:
            p = self._pos
        else:
            p3 = np.asarray(position, dtype=np.float64).reshape(-1)
            if p3.shape != (3,):
                raise ConfigError(f"position must be (x, y, z), got shape {p3.shape}")
            p = p3[[0, 2]]
        d = float(self.distance_field(p[None])[0])
        if math.isinf(d):
            d = float(self._field_for(self.episode, loose=True)(p[None])[0])
        return d

    # --- episode ------------------------------------------------------------------------
    def _ensure_world(self, scene: Scene) -> None:
        if self._world is None:
            _register_textures()
            self._world = _world_class()(
                scene, self.frame_size, self.frame_size, self.fov_deg, self.camera_height
            )
        elif self.scene is None or self.scene.scene_id != scene.scene_id:
            self._world.set_scene(scene)
        self.scene = scene

    def reset(self, episode: Episode) -> dict:
        """Start ``episode``: build its house if needed and place the agent at its start."""
        if not isinstance(episode, Episode):
            raise ConfigError(f"reset() needs an Episode, got {type(episode).__name__}")
        scene = generate_scene(episode.scene_id, self.house_config)
        self._ensure_world(scene)
        self.episode = episode
        self._pos = np.array([episode.start_position[0], episode.start_position[2]], float)
        self._heading0 = episode.start_heading
        self._turned_deg = 0
        self.steps = 0
        self.collided = False
        self.called_stop = False
        self.episode_over = False
        self.path = [self.position]
        self._field_for(episode)
        return self._observe()

    def step(self, action: AtomicAction) -> dict:
        """Execute one atomic action and return the new observation."""
        if self.episode is None:
            raise EpisodeStateError("step() before reset(episode)")
        if self.episode_over:
            raise EpisodeStateError(f"episode {self.episode.episode_id!r} is over; reset first")
        if not isinstance(action, AtomicAction):
            raise ConfigError(f"step() needs an AtomicAction, got {action!r}")
        self.steps += 1
        self.collided = False
        if action is AtomicAction.STOP:
            self.called_stop = True
            self.episode_over = True
            return self._copy_obs(self._last_obs)
        if action.is_turn:
            if abs(action.turn_deg) != self.turn_unit:
                raise ConfigError(
                    f"{action.name} does not match this env's turn unit of {self.turn_unit} degrees"
                )
            self._turned_deg = (self._turned_deg + int(action.turn_deg)) % 360
        else:
            target = self._pos + action.forward_m * forward_vector(self.heading)
            if self.navgrid().blocked(target[None])[0]:
                self.collided = True
            else:
                self._pos = target
                self.path.append(self.position)
        if self.steps >= self.max_steps:
            self.episode_over = True
        return self._observe()

    def _observe(self) -> dict:
        world = self._world
        world.set_pose(self._pos[0], self._pos[1], self.heading + math.pi / 2)
        rgb = world.render_obs()
        depth = world.read_depth() if self.render_depth else None
        self._last_obs = {
            "rgb": rgb,
            "depth": depth,
            "pose": self.pose,
            "instruction": {"text": self.episode.instruction_text},
        }
        return self._copy_obs(self._last_obs)

    @staticmethod
    def _copy_obs(obs: dict) -> dict:
        return {
            "rgb": obs["rgb"].copy(),
            "depth": None if obs["depth"] is None else obs["depth"].copy(),
            "pose": obs["pose"].copy(),
            "instruction": dict(obs["instruction"]),
        }

    def close(self) -> None:
        """Release the OpenGL context."""
        if self._world is not None:
            self._world.close_all()
            self._world = None
            self.scene = None

    def __enter__(self) -> VLNEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""The embedded benchmark world: VLN-CE episodes in procedurally generated MiniWorld houses.

Public API (the world contract)::

    from evaluation.world import Episode, load_episodes, save_episodes, episodes_for_split
    from evaluation.world import VLNEnv, OracleFollower

Scenes are houses named by their seed ("house-00042", :mod:`.scenes`); motion, sensors and the
collision rule are R2R-CE's (:mod:`.env`); geodesic distances come from a 0.1 m navigation grid
(:mod:`.navgrid`); the oracle follows the distance field (:mod:`.oracle`); episodes and splits are
VLN-CE JSON (:mod:`.episodes`, :mod:`.splits`) with R2R-style instructions (:mod:`.instructions`).
Importing this package does not import MiniWorld or OpenGL; the first ``VLNEnv.reset`` does.
"""

from evaluation.world.env import VLNEnv
from evaluation.world.episodes import (
    Episode,
    heading_from_quaternion,
    load_episodes,
    quaternion_from_heading,
    save_episodes,
)
from evaluation.world.navgrid import NavGrid
from evaluation.world.oracle import OracleFollower
from evaluation.world.scenes import HouseConfig, Scene, generate_scene, scene_id_for_seed
from evaluation.world.splits import (
    DIFFICULTIES,
    SPLITS,
    EpisodeConfig,
    episodes_for_split,
    generate_episodes,
    split_names,
    split_scene_ids,
)

__all__ = [
    "DIFFICULTIES",
    "SPLITS",
    "Episode",
    "EpisodeConfig",
    "HouseConfig",
    "NavGrid",
    "OracleFollower",
    "Scene",
    "VLNEnv",
    "episodes_for_split",
    "split_names",
    "generate_episodes",
    "generate_scene",
    "heading_from_quaternion",
    "load_episodes",
    "quaternion_from_heading",
    "save_episodes",
    "scene_id_for_seed",
    "split_scene_ids",
]

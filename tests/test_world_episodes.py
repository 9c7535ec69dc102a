"""Episodes: VLN-CE JSON(.gz) round trip, a real-format fixture, generation, splits."""

import gzip
import json
import math

import numpy as np
import pytest

from evaluation.world import (
    Episode,
    episodes_for_split,
    heading_from_quaternion,
    load_episodes,
    quaternion_from_heading,
    save_episodes,
)
from evaluation.world.scenes import generate_scene
from evaluation.world.splits import (
    SPLITS,
    EpisodeConfig,
    generate_episodes,
    navgrid_for,
    split_path,
    split_scene_ids,
)
from flowdec.errors import ConfigError

#: Two episodes written the way VLN-CE's R2R_VLNCE_v1-3 files are (ints, tokens, a vocab).
VLNCE_FIXTURE = {
    "episodes": [
        {
            "episode_id": 1,
            "trajectory_id": 4,
            "scene_id": "mp3d/7y3sRwLe3Va/7y3sRwLe3Va.glb",
            "start_position": [-16.267, 0.152, 0.716],
            "start_rotation": [0, 0.7071, 0, 0.7071],
            "info": {"geodesic_distance": 6.425},
            "goals": [{"position": [-12.195, 0.152, 3.101], "radius": 3.0}],
            "instruction": {
                "instruction_text": "Walk past the couch and stop at the door.",
                "instruction_tokens": [2384, 1703, 2300, 528, 15, 2096, 0],
            },
            "reference_path": [
                [-16.267, 0.152, 0.716],
                [-14.0, 0.152, 2.0],
                [-12.195, 0.152, 3.101],
            ],
        },
        {
            "episode_id": 2,
            "trajectory_id": 5,
            "scene_id": "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb",
            "start_position": [1.0, 0.0, 2.0],
            "start_rotation": [0.0, 0.0, 0.0, 1.0],
            "goals": [{"position": [4.0, 0.0, 6.0], "radius": None}],
            "instruction": {"instruction_text": "Go left.", "language": "en-US"},
            "reference_path": [[1.0, 0.0, 2.0], [4.0, 0.0, 6.0]],
        },
    ],
    "instruction_vocab": {"word_list": ["<pad>", "walk"]},
}


def test_reads_a_real_vlnce_file(tmp_path):
    path = tmp_path / "val_unseen.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump(VLNCE_FIXTURE, f)
    a, b = load_episodes(path)
    assert a.episode_id == "1" and a.trajectory_id == 4
    assert a.scene_id == "mp3d/7y3sRwLe3Va/7y3sRwLe3Va.glb"
    assert a.instruction_text == "Walk past the couch and stop at the door."
    assert a.goal_radius == 3.0 and a.goal_position == (-12.195, 0.152, 3.101)
    assert math.isclose(a.start_heading, math.pi / 2, abs_tol=1e-3)  # 90 degrees left of -z
    assert len(a.reference_path) == 3 and a.info["geodesic_distance"] == 6.425
    assert b.goal_radius == 3.0 and b.start_heading == 0.0


def test_round_trip_json_and_gz(tmp_path):
    episodes = generate_episodes("house-00004", 2, stream=5, prefix="rt")
    for name in ("eps.json", "eps.json.gz"):
        save_episodes(tmp_path / name, episodes)
        assert load_episodes(tmp_path / name) == episodes
    d = episodes[0].to_dict()
    assert set(d) >= {
        "episode_id",
        "scene_id",
        "start_position",
        "start_rotation",
        "goals",
        "instruction",
        "reference_path",
    }
    assert d["instruction"] == {"instruction_text": episodes[0].instruction_text}
    assert Episode.from_dict(json.loads(json.dumps(d))) == episodes[0]


def test_bad_files_raise_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_episodes(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text(json.dumps({"data": []}))
    with pytest.raises(ConfigError, match="episodes"):
        load_episodes(tmp_path / "x.json")
    with pytest.raises(ConfigError, match="VLN-CE episode"):
        Episode.from_dict({"episode_id": 1})


def test_quaternion_heading_round_trip():
    for h in np.linspace(-3.0, 3.0, 7):
        assert math.isclose(heading_from_quaternion(quaternion_from_heading(h)), h, abs_tol=1e-12)


def test_generation_is_deterministic_and_valid():
    a = generate_episodes("house-00006", 3, stream=1, prefix="train")
    assert a == generate_episodes("house-00006", 3, stream=1, prefix="train")
    assert a != generate_episodes("house-00006", 3, stream=2, prefix="train")
    config = EpisodeConfig()
    scene = generate_scene("house-00006")
    grid = navgrid_for("house-00006")
    for e in a:
        geo = e.info["geodesic_distance"]
        assert config.geodesic_range[0] <= geo <= config.geodesic_range[1]
        assert 1 <= e.info["rooms_crossed"] <= 3
        assert e.goal_radius == 3.0
        start = np.array(e.start_position)[[0, 2]]
        assert not grid.blocked(start[None])[0]
        goal_obj = next(o for o in scene.objects if o.name == e.info["goal_object"])
        goal = np.array(e.goal_position)[[0, 2]]
        assert np.linalg.norm(goal - goal_obj.position) < goal_obj.radius + 0.25 + 0.4
        assert goal_obj.name in e.instruction_text and e.instruction_text.endswith(".")
        ref = np.array(e.reference_path)[:, [0, 2]]
        assert np.allclose(ref[0], start, atol=1e-3) and np.allclose(ref[-1], goal, atol=1e-3)
        assert np.linalg.norm(np.diff(ref, axis=0), axis=1).max() <= 0.25 + 1e-3


def test_splits_are_shipped_and_unseen_houses_are_never_trained_on():
    assert set(split_scene_ids("val_unseen")).isdisjoint(split_scene_ids("train"))
    assert set(split_scene_ids("val_seen")) <= set(split_scene_ids("train"))
    unseen = episodes_for_split("val_unseen")
    spec = SPLITS["val_unseen"]
    assert len(unseen) == spec.num_scenes * spec.per_scene
    assert {e.scene_id for e in unseen} <= set(split_scene_ids("val_unseen"))
    first = episodes_for_split("val_unseen", 5)
    assert len({e.scene_id for e in first}) == 5 and first == unseen[:5]
    # the shipped file is what the generator gives
    house = unseen[0].scene_id
    shipped = [e for e in unseen if e.scene_id == house]
    assert shipped == generate_episodes(house, spec.per_scene, spec.stream, "val_unseen")
    assert split_path("val_unseen").endswith("val_unseen.json.gz")
    with pytest.raises(ConfigError, match="unknown split"):
        episodes_for_split("test")
    with pytest.raises(ConfigError):
        episodes_for_split("val_unseen", 10**6)


def test_near_difficulty_splits_hold_their_calibration():
    from evaluation.harness.config import SPLITS as HARNESS_SPLITS
    from evaluation.world.splits import DIFFICULTIES, parse_split, split_names

    assert tuple(split_names()) == HARNESS_SPLITS  # the harness accepts exactly these
    spec, difficulty = parse_split("val_unseen-near")
    assert difficulty == "near" and spec == SPLITS["val_unseen"]
    assert parse_split("train-near")[0].per_scene == 40
    cfg = DIFFICULTIES["near"]
    lo, hi = cfg.geodesic_range
    near = episodes_for_split("val_unseen-near")
    assert len(near) == 200 and near != episodes_for_split("val_unseen")
    crossed = [e.info["rooms_crossed"] for e in near]
    assert set(crossed) <= {0, 1} and 0 in crossed  # same-room starts occur
    assert all(lo <= e.info["geodesic_distance"] <= hi for e in near)
    assert all(e.goals[0]["radius"] == 3.0 < lo for e in near)  # stopping at once fails
    house = near[0].scene_id
    shipped = [e for e in near if e.scene_id == house]
    assert shipped == generate_episodes(house, 10, 3, "val_unseen-near", cfg)
    for bad in ("val_unseen-far", "val_unseen-vlnce", "near"):
        with pytest.raises(ConfigError, match="unknown split"):
            episodes_for_split(bad)

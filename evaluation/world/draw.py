"""Draw docs/world.png: frames along an oracle run and the top-down map with the reference path.

``python -m evaluation.world.draw [--out docs/world.png] [--episode N] [--frame-size 224]``
"""

from __future__ import annotations

import argparse
import math
import textwrap

import numpy as np

from evaluation.world import OracleFollower, VLNEnv, episodes_for_split, generate_scene
from evaluation.world.splits import navgrid_for


def draw(out: str, episode_index: int = 0, frame_size: int = 224, split: str = "val_unseen"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches as patches
    import matplotlib.pyplot as plt

    episode = episodes_for_split(split)[episode_index]
    scene = generate_scene(episode.scene_id)
    grid = navgrid_for(episode.scene_id)
    env = VLNEnv(frame_size=frame_size)
    oracle = OracleFollower(env)
    frames = [(env.reset(episode), "start", env.position.copy())]
    while not env.episode_over:
        action = oracle.action()
        obs = env.step(action)
        frames.append((obs, action.name, env.position.copy()))
    agent_path = np.array(env.path)[:, [0, 2]]
    env.close()
    picks = np.linspace(0, len(frames) - 1, 4).round().astype(int)

    fig = plt.figure(figsize=(16, 8.6))
    gs = fig.add_gridspec(2, 4, width_ratios=[1, 1, 1.1, 1.1])
    for k, idx in enumerate(picks):
        obs, name, _ = frames[idx]
        ax = fig.add_subplot(gs[k // 2, k % 2])
        ax.imshow(obs["rgb"])
        ax.set_title(f"step {idx}: {name}", fontsize=10)
        ax.axis("off")
    ax = fig.add_subplot(gs[:, 2:])
    x0, x1, z0, z1 = scene.bounds
    nav = np.where(grid.navigable, 0.93, 1.0)
    ax.imshow(
        nav,
        cmap="gray",
        vmin=0,
        vmax=1,
        origin="upper",
        extent=(
            grid.origin[0],
            grid.origin[0] + grid.shape[1] * grid.cell_size,
            grid.origin[1] + grid.shape[0] * grid.cell_size,
            grid.origin[1],
        ),
    )
    for room in scene.rooms:
        if not room.is_corridor:
            ax.text(
                *room.center,
                f"{room.name}\nroom",
                ha="center",
                va="center",
                fontsize=8,
                color="0.45",
            )
    for a, b in scene.wall_segments():
        ax.plot([a[0], b[0]], [a[1], b[1]], color="k", lw=2)
    for o in scene.objects:
        color = o.color if o.color and o.color != "grey" else ("0.5" if o.color else "tab:brown")
        ax.add_patch(patches.Circle(o.position, o.radius, color=color, alpha=0.8))
        ax.text(o.position[0], o.position[1] - o.radius - 0.15, o.name, fontsize=7, ha="center")
    ref = np.array(episode.reference_path)[:, [0, 2]]
    ax.plot(ref[:, 0], ref[:, 1], "-", color="tab:blue", lw=2.5, label="reference path")
    ax.plot(
        agent_path[:, 0], agent_path[:, 1], ":", color="tab:orange", lw=2, label="oracle follower"
    )
    sx, _, sz = episode.start_position
    h = episode.start_heading
    ax.arrow(
        sx,
        sz,
        -0.6 * math.sin(h),
        -0.6 * math.cos(h),
        width=0.08,
        color="tab:green",
        length_includes_head=True,
    )
    gx, _, gz = episode.goal_position
    ax.add_patch(
        patches.Circle(
            (gx, gz),
            episode.goal_radius,
            fill=False,
            ls="--",
            color="tab:red",
            label=f"success radius {episode.goal_radius} m",
        )
    )
    ax.plot([gx], [gz], "*", color="tab:red", ms=14)
    ax.set_xlim(x0 - 0.5, x1 + 0.5)
    ax.set_ylim(z1 + 0.5, z0 - 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(
        f"{episode.scene_id}, episode {episode.episode_id}: "
        f"{episode.info['geodesic_distance']:.1f} m geodesic",
        fontsize=10,
    )
    fig.suptitle("\n".join(textwrap.wrap(f'"{episode.instruction_text}"', 150)), fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/world.png")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--frame-size", type=int, default=224)
    parser.add_argument("--split", default="val_unseen")
    args = parser.parse_args(argv)
    draw(args.out, args.episode, args.frame_size, args.split)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

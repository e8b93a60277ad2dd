"""Looking at demonstration sets: a few episodes through the top camera, and where every set's wounds lie.

    python -m mani_skill_cataract.demos show demos/left_2-low_poly.h5 demos/right_2-low_poly.h5 --out runs/show

writes into ``--out``:

- ``episodes.png``: the last top-camera frame of each shown episode, side by side (the wound visible);
- ``episodes.mp4``: the same episodes frame by frame, a shorter one holding its last frame (not with ``--no-video``);
- ``wounds.png``: a polar plot of every episode's external wound: its clock angle and its distance from the optical
  axis, a colour per surgeon, a marker per outcome, the sectors drawn;
- ``table.md``: the sets' statistics (:func:`~mani_skill_cataract.demos.stats.markdown_table`).

A set holds env states, no images: each shown episode is reset with its seed and its recorded states are set one by
one in an env that makes images, which paints the wound from the tissue state. Every set is read and checked
before an env is made, and the outputs are written only once all of them are ready, each atomically: an error
leaves the folder as it was.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import h5py
import imageio.v2 as imageio
import imageio_ffmpeg
import matplotlib
import numpy as np
from mani_skill.trajectory.utils import dict_to_list_of_dicts
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from PIL import Image, ImageDraw, ImageFont

from mani_skill_cataract.anatomy import EyeParams
from mani_skill_cataract.demos.files import QUALIFIED_ENV_ID, DemoSetError, atomic_path, open_set, set_paths
from mani_skill_cataract.demos.stats import CONTROL_HZ, find_sets, markdown_table
from mani_skill_cataract.incision.sectors import SECTOR_NAMES, SectorLayout

CAMERA = "top"
SCALE = 2  # sensor pixels shown 2x2 (nearest neighbour: the 128 px images stay legible and honest)
CAPTION_PX = 32
GAP_PX = 8  # with tiles of SCALE * 128 px, frame widths and heights stay multiples of 8, as the video encoder wants
CHANGED = 16  # a pixel has changed when one of its channels moved by more than this (of 255)
OUTPUTS = dict(grid="episodes.png", video="episodes.mp4", wounds="wounds.png", table="table.md")


@dataclass
class ShownEpisode:
    """One episode rendered from its env states."""

    set_name: str
    entry: dict  # the episode's entry in the set's .json
    frames: list[np.ndarray]  # (H, W, 3) uint8 top-camera frames: every state, or the first and the last only
    wound_only: np.ndarray  # the last tissue state under the first state's tool: differs from frames[0] by the wound
    wound_px: tuple[float, float] | None  # (row, col) of the external wound's centre in the frames; None: no wound

    @property
    def wound_mask(self) -> np.ndarray:
        """(H, W) bool: the pixels the wound changed (the tool's motion left out)."""
        return changed(self.frames[0], self.wound_only)

    def caption(self) -> str:
        inc = self.entry.get("incision") or {}
        outcome = "success" if self.entry.get("success") else "failure"
        sector = inc.get("sector", -1)
        where = SECTOR_NAMES[sector] if sector >= 0 else "no wound"
        return f"{self.set_name}\n#{self.entry['episode_id']} {outcome}, {where}, {self.entry['elapsed_steps']} steps"


def has_wound(incision: dict | None) -> bool:
    """Whether an episode's incision summary places a wound (an episode may end before the blade cuts)."""
    inc = incision or {}
    return inc.get("sector", -1) >= 0 and math.isfinite(inc.get("wound_phi_deg", math.nan))


def changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) bool: where two frames differ by more than :data:`CHANGED` in some channel."""
    return np.abs(a.astype(np.int16) - b.astype(np.int16)).max(-1) > CHANGED


def expand(paths: list[str | Path]) -> list[Path]:
    """The ``.h5`` of each set named (by either file or its stem), a folder standing for the sets in it."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            found = find_sets(p)
            if not found:
                raise DemoSetError(f"{p}: a folder with no set in it (NAME.h5 with its NAME.json)")
            out += found
        else:
            out.append(set_paths(p)[0])
    return list(dict.fromkeys(out))  # each set once, in the order given


def _read(node) -> dict | np.ndarray:
    """An HDF5 group as nested dicts of arrays, read in one go: indexing the file step by step would decompress
    each step's chunk again, and the chunks span whole episodes."""
    if isinstance(node, h5py.Group):
        return {k: _read(v) for k, v in node.items()}
    return node[()]


def read_states(h5: h5py.File, entry: dict, every_step: bool) -> list[dict]:
    """An episode's env states (the first and the last only unless ``every_step``), checked to be there."""
    name = f"traj_{entry['episode_id']}"
    if "env_states" not in h5[name]:
        raise DemoSetError(f"{h5.filename}: {name} has no env_states to render from (record with env states)")
    try:
        states = dict_to_list_of_dicts(_read(h5[name]["env_states"]))
    except (OSError, KeyError) as e:
        raise DemoSetError(f"{h5.filename}: {name}/env_states cannot be read ({e})") from None
    if len(states) < 2:
        raise DemoSetError(f"{h5.filename}: {name} has {len(states)} env states, no motion to show")
    return states if every_step else [states[0], states[-1]]


def pick(metas: list[dict], n: int) -> list[tuple[int, dict]]:
    """``n`` episodes as (set index, entry), taken in turn from each set so that every set (surgeon) shows."""
    queues = [[(i, ep) for ep in meta["episodes"]] for i, meta in enumerate(metas)]
    return [x for turn in itertools.zip_longest(*queues) for x in turn if x is not None][:n]


def _top(obs: dict) -> np.ndarray:
    return obs["sensor_data"][CAMERA]["rgb"][0].cpu().numpy()


def wound_pixel(env: gym.Env, obs: dict, incision: dict) -> tuple[float, float] | None:
    """(row, col) in the top frames of the external wound's centre: on the anterior cornea, ``entry_inside_limbus``
    inside this episode's limbus at the clock angle ``wound_phi``, projected with the camera's matrices."""
    if not has_wound(incision):
        return None
    eye = env.unwrapped.eye
    r = eye.limbus_radius_m[:1] - incision["entry_inside_limbus_mm"] * 1e-3
    z = float(eye.cornea_anterior_z_m(r[:, None])[0, 0])
    phi, r = math.radians(incision["wound_phi_deg"]), float(r[0])
    param = obs["sensor_param"][CAMERA]
    extrinsic, intrinsic = (param[k][0].cpu().double().numpy() for k in ("extrinsic_cv", "intrinsic_cv"))
    u, v, w = intrinsic @ (extrinsic @ np.array([r * math.cos(phi), r * math.sin(phi), z, 1.0]))
    return v / w, u / w


def render_episode(env: gym.Env, set_name: str, entry: dict, states: list[dict]) -> ShownEpisode:
    """Reset ``env`` (an image-making env of the set's kwargs) with the episode's seed, then set each state and
    take the top camera's frame."""
    options = (entry.get("reset_kwargs") or {}).get("options")
    env.reset(seed=entry["episode_seed"], options=options)
    u = env.unwrapped
    frames = []
    for state in states:
        u.set_state_dict(state)
        obs = u.get_obs()
        frames.append(_top(obs))
    wound_px = wound_pixel(env, obs, entry.get("incision"))
    # The tool of the first state over the tissue of the last: what differs from the first frame is the wound alone
    # (the last frame of a low-poly episode, which ends as the wound opens, has the blade in it).
    u.set_state_dict(dict(states[-1], articulations=states[0]["articulations"]))
    return ShownEpisode(set_name, entry, frames, _top(u.get_obs()), wound_px)


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
        return ImageFont.load_default()


def _caption(text: str, width: int) -> np.ndarray:
    img = Image.new("RGB", (width, CAPTION_PX), "white")
    ImageDraw.Draw(img).multiline_text((3, 1), text, fill="black", font=_font(11), spacing=2)
    return np.asarray(img)


def grid(episodes: list[ShownEpisode], step: int | None = None) -> np.ndarray:
    """The episodes' frames at ``step`` (default: the last; a shorter episode holds its last) side by side,
    each enlarged :data:`SCALE` times under its caption."""
    tiles = []
    for ep in episodes:
        frame = ep.frames[-1 if step is None else min(step, len(ep.frames) - 1)]
        big = frame.repeat(SCALE, 0).repeat(SCALE, 1)
        tiles.append(np.concatenate([_caption(ep.caption(), big.shape[1]), big]))
    gap = np.full((tiles[0].shape[0], GAP_PX, 3), 255, np.uint8)
    return np.concatenate([x for t in tiles for x in (t, gap)][:-1], axis=1)


def sector_frame(ax, layout: SectorLayout, limbus_mm: float, r_min: float, r_max: float, fontsize: int) -> None:
    """A polar wound plot's frame: the limbus dashed, the sectors' boundaries and names, whole-mm radii."""
    ring = np.linspace(0, 2 * math.pi, 361)
    ax.plot(ring, np.full_like(ring, limbus_mm), "--", color="0.4", lw=1)
    for i, sector in enumerate(SECTOR_NAMES):
        lo, hi = layout.sector_bounds_rad(i)
        ax.plot([lo, lo], [r_min, r_max], color="0.25", lw=1.2)
        ax.text((lo + hi) / 2, limbus_mm + 0.55, sector, ha="center", va="center", fontsize=fontsize, color="0.15")
    ax.set_rlim(r_min, r_max)
    ax.set_rticks(np.arange(math.ceil(r_min), r_max, 1.0))  # whole mm: the sector labels stay clear of them
    ax.set_thetagrids(range(0, 360, 30), fontsize=fontsize)


def wound_figure(metas: list[dict], names: list[str]) -> Figure:
    """The polar plot of every episode's external wound (clock angle; mm from the optical axis: the default eye's
    limbus radius less the entry's distance inside it), a colour per surgeon, filled circles for successes and
    crosses for failures, over the sectors of the first set's layout."""
    limbus_mm = EyeParams().cornea_diameter_mm / 2
    layout_name = metas[0]["env_info"]["env_kwargs"].get("sector_layout", "symmetric")
    layout = SectorLayout.named(layout_name)
    points: dict[str, list[tuple[float, float, bool]]] = {}  # surgeon -> (theta rad, r mm, success)
    for meta, name in zip(metas, names):
        for ep in meta["episodes"]:
            inc = ep.get("incision")
            if not has_wound(inc):
                continue
            surgeon = ep.get("surgeon") or (meta.get("surgeon") or {}).get("name") or name
            theta, r = math.radians(inc["wound_phi_deg"]), limbus_mm - inc["entry_inside_limbus_mm"]
            points.setdefault(surgeon, []).append((theta, r, bool(ep.get("success"))))
    radii = [r for pts in points.values() for _, r, _ in pts]
    missing = sum(len(meta["episodes"]) for meta in metas) - len(radii)
    unplaced = f" ({missing} more without a wound)" if missing else ""
    r_min, r_max = max(0.0, min([limbus_mm - 3.0, *(r - 0.5 for r in radii)])), limbus_mm + 1.0

    fig = Figure(figsize=(7, 7.3))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="polar")
    colours = matplotlib.colormaps["tab10"]
    for i, (surgeon, pts) in enumerate(points.items()):
        for ok, marker in ((True, "o"), (False, "x")):
            sel = [(t, r) for t, r, s in pts if s == ok]
            if sel:
                t, r = zip(*sel)
                ax.scatter(t, r, marker=marker, s=36, color=colours(i % 10), alpha=0.85, linewidths=1.5, zorder=3)
    sector_frame(ax, layout, limbus_mm, r_min, r_max, fontsize=9)
    ax.set_rlabel_position(75)
    ax.set_title(
        f"external wounds of {len(radii)} episodes{unplaced}, {layout_name} sectors\n"
        f"radius: mm from the optical axis (dashed: limbus, {limbus_mm:.2f} mm); 0 deg temporal (+x)",
        fontsize=10,
    )
    handles = [Line2D([], [], ls="", marker="s", color=colours(i % 10), label=s) for i, s in enumerate(points)]
    handles += [
        Line2D([], [], ls="", marker="o", color="k", label="success"),
        Line2D([], [], ls="", marker="x", color="k", label="failure"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 5), fontsize=9, frameon=False)
    return fig


def write_video(path: Path, frames) -> None:
    """H.264 MP4 of equally sized (H, W, 3) uint8 frames (H and W multiples of 8) at the task's control rate, streamed
    to ffmpeg. imageio's own writer picks the container from the file's suffix, which a temporary name lacks."""
    writer = None
    try:
        for frame in frames:
            if writer is None:
                size = (frame.shape[1], frame.shape[0])
                opts = dict(fps=CONTROL_HZ, macro_block_size=8, output_params=["-f", "mp4"])
                writer = imageio_ffmpeg.write_frames(str(path), size, **opts)
                writer.send(None)  # starts ffmpeg
            writer.send(np.ascontiguousarray(frame))
    finally:
        if writer is not None:
            writer.close()  # ends ffmpeg, on an error too (atomic_path then drops the file)


@dataclass
class Shown:
    """What :func:`gather` made of some sets, ready to be written."""

    episodes: list[ShownEpisode]
    figure: Figure  # the wounds' polar plot
    table: str  # the sets' Markdown table

    def write(self, out: str | Path, video: bool = True) -> dict[str, Path]:
        """Write :data:`OUTPUTS` (the video only with ``video``, which needs every step's frame) into ``out``; returns
        them by key. Each is written to a temporary file first, and they replace their destinations only once every
        one is complete: an error leaves ``out`` as it was."""
        files = {k: Path(out) / name for k, name in OUTPUTS.items() if video or k != "video"}
        with contextlib.ExitStack() as stack:
            tmp = {k: stack.enter_context(atomic_path(p)) for k, p in files.items()}
            imageio.imwrite(tmp["grid"], grid(self.episodes), format="png")
            if video:
                steps = max(len(ep.frames) for ep in self.episodes)
                write_video(tmp["video"], (grid(self.episodes, t) for t in range(steps)))
            self.figure.savefig(tmp["wounds"], format="png", dpi=100)
            tmp["table"].write_text(self.table + "\n")
        return files


def gather(
    paths: list[str | Path], episodes: int = 4, every_step: bool = True, envs: dict[str, gym.Env] | None = None
) -> Shown:
    """Render ``episodes`` episodes of the sets (taken in turn from each; every state's frame, or the first and the
    last only), plot all their wounds and tabulate the sets. Raises :class:`DemoSetError` naming the file when a set
    cannot be read: every set is read and checked before the first env is made (which takes seconds).

    ``envs``: image-making envs by their kwargs, used and added to, for the caller to close (a session showing set
    after set makes each env once); without it the envs made here are closed here."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes} is not accepted: at least 1")
    h5_paths = expand(paths)
    if not h5_paths:
        raise ValueError("no set to show: name at least one")
    with contextlib.ExitStack() as stack:
        opened = [stack.enter_context(open_set(p)) for p in h5_paths]
        metas = [meta for _, meta in opened]
        table = markdown_table(h5_paths)
        shown = pick(metas, episodes)
        states = [read_states(opened[i][0], entry, every_step) for i, entry in shown]
    owned = envs is None
    envs = {} if owned else envs  # one per distinct kwargs (as JSON): sets of one stage share it
    try:
        rendered = []
        for (i, entry), ep_states in zip(shown, states):
            kwargs = dict(metas[i]["env_info"]["env_kwargs"], obs_mode="rgb")  # recorded with "none"
            key = json.dumps(kwargs, sort_keys=True)
            if key not in envs:
                envs[key] = gym.make(QUALIFIED_ENV_ID, **kwargs)
            rendered.append(render_episode(envs[key], h5_paths[i].stem, entry, ep_states))
    finally:
        for env in envs.values() if owned else ():
            env.close()
    return Shown(rendered, wound_figure(metas, [p.stem for p in h5_paths]), table)


def show_sets(
    paths: list[str | Path], out: str | Path, episodes: int = 4, video: bool = True
) -> tuple[Shown, dict[str, Path]]:
    """:func:`gather` then :meth:`Shown.write`: what was shown and the files written."""
    shown = gather(paths, episodes, every_step=video)
    return shown, shown.write(out, video)

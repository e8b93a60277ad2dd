"""The eye's scene, built once per reconfiguration and initialised per episode (ManiSkill's ``SceneBuilder``).

It owns what the renderer draws of the eye: its parts (one actor per part, or per part and sub-scene when the eyes
differ), the drape around it, the glassy cornea shown to people, and the wound: textured tiles over the cornea,
their painter and the queue of voxels removed since they were last painted.
"""

from __future__ import annotations

import warnings
from typing import Sequence

import numpy as np
import sapien
import torch
from mani_skill.utils.scene_builder import SceneBuilder
from mani_skill.utils.structs import Actor

from mani_skill_cataract.anatomy import EyeParams
from mani_skill_cataract.anatomy.eye import mesh_dir
from mani_skill_cataract.anatomy.meshes import APPEARANCE, DRAPE_HEIGHT_M, GLASS_APPEARANCE, RENDER_MESH, RENDERED_PARTS
from mani_skill_cataract.paths import EYE_ASSET_DIR
from mani_skill_cataract.tissue import TissueModel
from mani_skill_cataract.tissue.store import wound_tile_dir
from mani_skill_cataract.tissue.visual import TEXELS_PER_TILE, TILES, WoundPainter


class EyeSceneBuilder(SceneBuilder):
    """The eye of ``params`` (one per sub-scene) at ``stage``, in ``env``'s scene.

    :meth:`build` makes the parts, the drape and (for a human render on the CPU) the glass; :meth:`build_wound` the
    wound's tiles, where images are made. Steps :meth:`queue_wound` what they remove; every render path calls
    :meth:`paint_wound` first, so an env that steps with state obs and renders now and then does not paint and upload
    textures every step.
    """

    def __init__(self, env, params: Sequence[EyeParams], stage: str):
        super().__init__(env)
        self.params, self.stage = tuple(params), stage
        self.parts: dict[str, Actor] = {}
        self.drape: Actor | None = None
        self.wound_tiles: dict[tuple[int, int], Actor] = {}
        self._painter: WoundPainter | None = None
        self._tissue: TissueModel | None = None
        self._unpainted: list[tuple[torch.Tensor, torch.Tensor]] = []  # (env, ids) removed since the last paint
        self._warned_undrawn = False

    @property
    def draws_wound(self) -> bool:
        """Whether the wound's tiles were built (they are where the env makes images)."""
        return self._painter is not None

    # ------------------------------------------------------------------------------------------ build
    def build(self, build_config_idxs=None) -> None:
        materials = self._materials()
        if len(set(self.params)) == 1:
            folder = mesh_dir(self.params[0], self.stage)
            self.parts = {part: self._build_part(part, folder, materials[part], None) for part in RENDERED_PARTS}
        else:
            for part in RENDERED_PARTS:
                actors = [
                    self._build_part(part, mesh_dir(p, self.stage), materials[part], i)
                    for i, p in enumerate(self.params)
                ]
                self.parts[part] = Actor.merge(actors, name=part)
        self.drape = self.build_drape()
        self.scene_objects = dict(self.parts, drape=self.drape)
        if self.env.render_mode is not None and not self.env.gpu_sim_enabled:
            self._build_glass()

    def build_drape(self) -> Actor:
        """A surgical drape around the eye: the dark field the eye is seen against."""
        builder = self.scene.create_actor_builder()
        builder.add_cylinder_visual(
            pose=sapien.Pose([0, 0, DRAPE_HEIGHT_M], [0.7071068, 0, 0.7071068, 0]),
            radius=0.06,
            half_length=0.0005,
            material=sapien.render.RenderMaterial(base_color=[0.12, 0.3, 0.33, 1.0], roughness=0.9),
        )
        builder.initial_pose = sapien.Pose()
        return builder.build_static(name="drape")

    def _build_glass(self) -> None:
        # Hidden from the sensors (their shader cannot blend); shown to people. On the GPU, ManiSkill hides actors by
        # moving them (with GPU round trips every capture), so there the human view matches the sensors.
        look = GLASS_APPEARANCE
        glass = sapien.render.RenderMaterial(
            base_color=list(look["base_color"]), roughness=look["roughness"], metallic=0.0
        )
        builder = self.scene.create_actor_builder()
        builder.add_visual_from_file(
            str(mesh_dir(self.params[0], self.stage) / "render" / "cornea_glass.glb"), material=glass
        )
        builder.initial_pose = sapien.Pose()
        actor = builder.build_kinematic(name="cornea_glass")  # hide_visual needs a body
        self.scene.remove_from_state_dict_registry(actor)  # a view aid, not state: the same state either way
        self.env._hidden_objects.append(actor)

    def build_wound(self, tissue: TissueModel, drawn: bool) -> None:
        """Per sub-scene, the textured tiles that show ``tissue``'s wound (see :mod:`~mani_skill_cataract.tissue.visual`);
        none if not ``drawn`` (an env that makes no images: 16 actors and textures per sub-scene saved)."""
        self._tissue = tissue
        if not drawn:
            return
        self._painter = WoundPainter(tissue.grid, self.env.num_envs)
        folder = wound_tile_dir(self.params[0], tissue.grid)
        self._textures: dict[tuple[int, int, int], sapien.render.RenderTexture2D] = {}
        self._bodies: dict[tuple[int, int, int], list] = {}
        blank = np.zeros((TEXELS_PER_TILE, TEXELS_PER_TILE, 4), dtype=np.uint8)
        for ti in range(TILES):
            for tj in range(TILES):
                per_scene = []
                for i in range(self.env.num_envs):
                    texture = sapien.render.RenderTexture2D(blank, "R8G8B8A8Unorm", filter_mode="nearest")
                    material = sapien.render.RenderMaterial(base_color=[1.0, 1.0, 1.0, 1.0], roughness=0.6)
                    material.base_color_texture = texture
                    builder = self.scene.create_actor_builder()
                    builder.add_visual_from_file(str(folder / f"tile_{ti}_{tj}.glb"), material=material)
                    builder.set_scene_idxs([i])
                    builder.initial_pose = sapien.Pose()
                    actor = builder.build_static(name=f"wound_{ti}_{tj}-{i}")
                    self._textures[(i, ti, tj)] = texture
                    self._bodies[(i, ti, tj)] = [
                        o.find_component_by_type(sapien.render.RenderBodyComponent) for o in actor._objs
                    ]
                    per_scene.append(actor)
                self.wound_tiles[(ti, tj)] = Actor.merge(per_scene, name=f"wound_{ti}_{tj}")
        for key in self._bodies:
            self._show_tile(key, False)

    def _materials(self) -> dict[str, sapien.render.RenderMaterial]:
        out = {}
        for part, look in APPEARANCE.items():
            mat = sapien.render.RenderMaterial(
                base_color=list(look["base_color"]), roughness=look["roughness"], metallic=look["metallic"]
            )
            if self.stage == "high_poly" and look["texture"]:
                # Mipmaps: a 1024-texel texture drawn over ~100 pixels would otherwise alias and thrash caches.
                mat.base_color_texture = sapien.render.RenderTexture2D(
                    str(EYE_ASSET_DIR / "textures" / look["texture"]), mipmap_levels=6
                )
                mat.base_color = [1.0, 1.0, 1.0, look["base_color"][3]]
            out[part] = mat
        return out

    def _build_part(self, part: str, folder, material, scene_idx: int | None) -> Actor:
        builder = self.scene.create_actor_builder()
        builder.add_visual_from_file(str(folder / f"{RENDER_MESH[part]}.glb"), material=material)
        name = part
        if scene_idx is not None:
            builder.set_scene_idxs([scene_idx])
            name = f"{part}-{scene_idx}"
        builder.initial_pose = sapien.Pose()
        return builder.build_static(name=name)

    # ------------------------------------------------------------------------------------------ episodes
    def initialize(self, env_idx: torch.Tensor, init_config_idxs=None) -> None:
        """Repaint ``env_idx``'s wounds from their whole cut state (after a reset or a restored state)."""
        if self._painter is None:
            return
        self.paint_wound()  # the queue's other envs; these are repainted whole below
        for env in env_idx.tolist():
            held = self._painter.painted_tiles(env)
            self._painter.clear(env)
            self._refresh(env, held | self._painter.paint(env, self._tissue.removed_ids(env)))

    def queue_wound(self, env: torch.Tensor, ids: torch.Tensor) -> None:
        """Voxels ``(env, ids)`` a step removed, to paint before the next image."""
        if self._painter is not None and len(ids):
            self._unpainted.append((env, ids))

    @property
    def wound_queued(self) -> bool:
        """Whether removed voxels wait to be painted (steps queue them; every render path paints them first)."""
        return bool(self._unpainted)

    def paint_wound(self) -> None:
        """Paint what steps removed since the last paint."""
        if self._painter is None:
            if self._tissue is not None and self.env._render_device is not None and not self._warned_undrawn:
                warnings.warn(
                    "this env was made with a state obs mode and no render_mode, so it draws no wound: its images "
                    "show the eye uncut; give it a render_mode or a visual obs mode to see the wound",
                    stacklevel=4,
                )
                self._warned_undrawn = True
            return
        if not self._unpainted:
            return
        env, ids = (torch.cat(x) for x in zip(*self._unpainted))
        self._unpainted = []
        for e in torch.unique(env).tolist():
            self._refresh(e, self._painter.paint(e, ids[env == e]))

    def _refresh(self, env: int, tiles) -> None:
        for ti, tj in tiles:
            image = self._painter.images[env, ti, tj]
            self._textures[(env, ti, tj)].upload(np.ascontiguousarray(image))
            self._show_tile((env, ti, tj), bool(image[..., 3].any()))

    def _show_tile(self, key: tuple[int, int, int], visible: bool) -> None:
        # On the CPU renderer an empty tile is not drawn at all; the GPU draws every tile (its alpha hides it).
        if not self.env.gpu_sim_enabled:
            for body in self._bodies[key]:
                body.visibility = 1.0 if visible else 0.0

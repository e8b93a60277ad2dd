"""Generation of the keratome's meshes and URDFs (deterministic: the same bytes on every run).

Files written to ``out_dir`` (normally ``KERATOME_ASSET_DIR``):

- ``blade_<w>mm.glb`` for each width ``w`` in ``BLADE_WIDTHS_MM``: the bevelled plate, in the tool frame
  (tip at the origin, see ``blade.py``), faceted so the bevels catch the light.
- ``shaft.glb``, ``handle.glb``: capsules along -x whose segment starts at their link's origin (shared by all
  widths; the URDF places those links at the plate's rear and the shaft's rear).
- ``keratome_<w>mm.urdf`` for each width.

URDF chain (all joint origins at the identity, so the tip's world position equals the prismatic joint values
and its rotation is ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``)::

    base (fixed root at the world origin)
      -tool_x (prismatic, x)-> x_link -tool_y (prismatic, y)-> y_link -tool_z (prismatic, z)-> z_link
      -tool_yaw (revolute, z)-> yaw_link -tool_pitch (revolute, y)-> pitch_link -tool_roll (revolute, x)->
    blade_tip (the TCP, tool frame)
      -fixed-> blade   (frame = tool frame)
      -fixed-> shaft   (frame at (rear_x, 0, 0) of the tool frame)
      -fixed-> handle  (frame at (rear_x - shaft_length, 0, 0))

``blade``, ``shaft`` and ``handle`` are separate links so that per-link segmentation tells blade from handle.
There are no collision shapes: PhysX contact is not used at this millimetre scale (the tissue model handles
blade-tissue interaction). Every link has a nominal inertial (0.01 kg, 1e-6 kg m^2) with its centre of mass
at the blade tip, so that turning the tool about its tip exerts no reaction on the translation joints: the
hand-held tool is position driven and should behave kinematically.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np
import trimesh

from mani_skill_cataract.agents.keratome.blade import BLADE_WIDTHS_MM, BladeGeometry

JOINT_NAMES: tuple[str, ...] = ("tool_x", "tool_y", "tool_z", "tool_yaw", "tool_pitch", "tool_roll")
TCP_LINK_NAME = "blade_tip"
BLADE_LINK_NAME, SHAFT_LINK_NAME, HANDLE_LINK_NAME = "blade", "shaft", "handle"

# Workspace box of the tip (m, world frame; the globe centre is at the origin, the corneal apex at z ~ 0.0125 m)
# and the rotation ranges (rad). Pitch stays away from the Euler chain's gimbal lock at +-pi/2.
WORKSPACE_LOW_M = (-0.016, -0.016, 0.002)
WORKSPACE_HIGH_M = (0.016, 0.016, 0.030)
YAW_LIMITS_RAD = (-2 * math.pi, 2 * math.pi)
PITCH_LIMITS_RAD = (-1.4, 1.4)
ROLL_LIMITS_RAD = (-math.pi, math.pi)
JOINT_LOWER = (*WORKSPACE_LOW_M, YAW_LIMITS_RAD[0], PITCH_LIMITS_RAD[0], ROLL_LIMITS_RAD[0])
JOINT_UPPER = (*WORKSPACE_HIGH_M, YAW_LIMITS_RAD[1], PITCH_LIMITS_RAD[1], ROLL_LIMITS_RAD[1])

LINK_MASS_KG = 0.01
LINK_INERTIA_KG_M2 = 1e-6

# PBR colours (linear RGBA, metallic, roughness): polished steel blade, brushed steel shaft, blue-grey handle.
BLADE_MATERIAL = dict(baseColorFactor=[0.86, 0.87, 0.90, 1.0], metallicFactor=1.0, roughnessFactor=0.18)
SHAFT_MATERIAL = dict(baseColorFactor=[0.70, 0.71, 0.74, 1.0], metallicFactor=1.0, roughnessFactor=0.35)
HANDLE_MATERIAL = dict(baseColorFactor=[0.30, 0.38, 0.48, 1.0], metallicFactor=0.0, roughnessFactor=0.6)

CAPSULE_SECTIONS = 32  # facets around a capsule: smooth at the handle's 3 mm diameter in a close-up camera


def width_tag(width_mm: float) -> str:
    """'2.75mm' for 2.75: the suffix of the per-width file names."""
    return f"{width_mm:g}mm"


def urdf_filename(width_mm: float) -> str:
    return f"keratome_{width_tag(width_mm)}.urdf"


def blade_mesh_filename(width_mm: float) -> str:
    return f"blade_{width_tag(width_mm)}.glb"


def blade_plate_mesh(blade: BladeGeometry) -> trimesh.Trimesh:
    """The double-bevelled plate: a closed, faceted mesh whose top and bottom faces are the four bevel planes
    of ``blade.blade_half_thickness_at`` (tip, shoulders and rear corners at zero thickness, the centre ridge
    rising from the tip to full thickness where the shoulder bevels meet, then flat to the rear edge)."""
    hw, h0 = blade.half_width_m, blade.half_thickness_m
    xs, xr = blade.shoulder_x_m, blade.rear_x_m
    xj = -blade.half_width_m / math.sin(blade.tip_half_angle_rad)  # where the shoulder bevels meet on y = 0
    T, Sl, Sr = (0.0, 0.0, 0.0), (xs, hw, 0.0), (xs, -hw, 0.0)
    Rl, Rr = (xr, hw, 0.0), (xr, -hw, 0.0)
    Jt, Ct, Jb, Cb = (xj, 0.0, h0), (xr, 0.0, h0), (xj, 0.0, -h0), (xr, 0.0, -h0)
    top = [(T, Sl, Jt), (T, Jt, Sr), (Sl, Rl, Ct), (Sl, Ct, Jt), (Sr, Ct, Rr), (Sr, Jt, Ct)]
    bottom = [
        (a, c, b) for (a, b, c) in [(T, Sl, Jb), (T, Jb, Sr), (Sl, Rl, Cb), (Sl, Cb, Jb), (Sr, Cb, Rr), (Sr, Jb, Cb)]
    ]
    back = [(Rl, Rr, Ct), (Rl, Cb, Rr)]
    triangles = np.array(top + bottom + back, dtype=np.float64)
    # One vertex per face corner: flat shading, so each bevel facet reflects as a plane.
    vertices = triangles.reshape(-1, 3)
    faces = np.arange(len(vertices)).reshape(-1, 3)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def capsule_along_minus_x(length_m: float, radius_m: float) -> trimesh.Trimesh:
    """Capsule whose segment runs from the origin to (-length, 0, 0)."""
    mesh = trimesh.creation.capsule(height=length_m, radius=radius_m, count=[CAPSULE_SECTIONS, CAPSULE_SECTIONS // 2])
    # trimesh builds it centred on the origin along +z: turn +z onto -x, then shift the segment's start to 0.
    rot = trimesh.transformations.rotation_matrix(-math.pi / 2, [0, 1, 0])
    mesh.apply_transform(rot)
    mesh.apply_translation([-length_m / 2, 0.0, 0.0])
    return mesh


def _with_material(mesh: trimesh.Trimesh, material: dict, name: str) -> trimesh.Trimesh:
    mesh.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(name=name, **material))
    return mesh


def _glb_bytes(mesh: trimesh.Trimesh, name: str) -> bytes:
    scene = trimesh.Scene()
    scene.add_geometry(mesh, geom_name=name, node_name=name)
    return scene.export(file_type="glb")


def _inertial(com_xyz: tuple[float, float, float]) -> str:
    i = LINK_INERTIA_KG_M2
    x, y, z = (f"{v:.9g}" for v in com_xyz)
    return (
        f'    <inertial>\n      <origin xyz="{x} {y} {z}" rpy="0 0 0"/>\n      <mass value="{LINK_MASS_KG:g}"/>\n'
        f'      <inertia ixx="{i:g}" ixy="0" ixz="0" iyy="{i:g}" iyz="0" izz="{i:g}"/>\n    </inertial>\n'
    )


def keratome_urdf(blade: BladeGeometry) -> str:
    """URDF text of the floating keratome of ``blade``'s width (see the module docstring for the chain)."""
    w = blade.width_mm
    shaft_x = blade.rear_x_m
    handle_x = blade.rear_x_m - blade.shaft_length_m
    lines = [f'<?xml version="1.0"?>\n<robot name="keratome_{width_tag(w)}">\n']

    def link(name: str, com=(0.0, 0.0, 0.0), mesh: str | None = None):
        text = f'  <link name="{name}">\n' + _inertial(com)
        if mesh is not None:
            text += (
                f'    <visual>\n      <origin xyz="0 0 0" rpy="0 0 0"/>\n'
                f'      <geometry><mesh filename="{mesh}"/></geometry>\n    </visual>\n'
            )
        lines.append(text + "  </link>\n")

    def joint(name, kind, parent, child, axis=None, limits=None, xyz=(0.0, 0.0, 0.0)):
        x, y, z = (f"{v:.9g}" for v in xyz)
        text = (
            f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
            f'    <origin xyz="{x} {y} {z}" rpy="0 0 0"/>\n'
        )
        if axis is not None:
            text += f'    <axis xyz="{axis}"/>\n'
            text += f'    <limit lower="{limits[0]:.9g}" upper="{limits[1]:.9g}" effort="1000" velocity="100"/>\n'
            text += '    <dynamics damping="0" friction="0"/>\n'
        lines.append(text + "  </joint>\n")

    chain = ["base", "x_link", "y_link", "z_link", "yaw_link", "pitch_link", TCP_LINK_NAME]
    axes = ["1 0 0", "0 1 0", "0 0 1", "0 0 1", "0 1 0", "1 0 0"]
    kinds = ["prismatic"] * 3 + ["revolute"] * 3
    for name in chain:
        link(name)
    for i, jname in enumerate(JOINT_NAMES):
        joint(jname, kinds[i], chain[i], chain[i + 1], axes[i], (JOINT_LOWER[i], JOINT_UPPER[i]))
    # Tool parts: centre of mass at the tip (see the module docstring), so offset by minus the link's origin.
    link(BLADE_LINK_NAME, mesh=blade_mesh_filename(w))
    link(SHAFT_LINK_NAME, com=(-shaft_x, 0.0, 0.0), mesh="shaft.glb")
    link(HANDLE_LINK_NAME, com=(-handle_x, 0.0, 0.0), mesh="handle.glb")
    joint("blade_fixed", "fixed", TCP_LINK_NAME, BLADE_LINK_NAME)
    joint("shaft_fixed", "fixed", TCP_LINK_NAME, SHAFT_LINK_NAME, xyz=(shaft_x, 0.0, 0.0))
    joint("handle_fixed", "fixed", TCP_LINK_NAME, HANDLE_LINK_NAME, xyz=(handle_x, 0.0, 0.0))
    lines.append("</robot>\n")
    return "".join(lines)


def write_keratome_assets(out_dir: pathlib.Path) -> list[pathlib.Path]:
    """Write every keratome mesh and URDF into ``out_dir`` (created if missing); returns the written paths."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    reference = BladeGeometry.from_width_mm(BLADE_WIDTHS_MM[0])  # shaft and handle do not depend on the width
    files: dict[str, bytes] = {}
    for w in BLADE_WIDTHS_MM:
        blade = BladeGeometry.from_width_mm(w)
        plate = _with_material(blade_plate_mesh(blade), BLADE_MATERIAL, "blade_steel")
        files[blade_mesh_filename(w)] = _glb_bytes(plate, "blade")
        files[urdf_filename(w)] = keratome_urdf(blade).encode()
    shaft = _with_material(
        capsule_along_minus_x(reference.shaft_length_m, reference.shaft_radius_m), SHAFT_MATERIAL, "shaft_steel"
    )
    handle = _with_material(
        capsule_along_minus_x(reference.handle_length_m, reference.handle_radius_m), HANDLE_MATERIAL, "handle_plastic"
    )
    files["shaft.glb"] = _glb_bytes(shaft, "shaft")
    files["handle.glb"] = _glb_bytes(handle, "handle")
    written = []
    for name in sorted(files):
        path = out_dir / name
        path.write_bytes(files[name])
        written.append(path)
    return written

"""Triangle meshes (trimesh) of a scene's samples and the stage, in the stage frame, mm."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
import trimesh.creation
import trimesh.remesh
from shapely.geometry import Polygon

from hardware.sim.scene import Scene
from hardware.sim.world import World


@dataclass(frozen=True)
class SampleMesh:
    """One sample's mesh and display colour."""

    name: str
    material: str
    mesh: trimesh.Trimesh
    color_rgb: tuple[int, int, int]


def sample_meshes(scene: Scene, *, relief_edge_mm: float = 1.5) -> list[SampleMesh]:
    """Meshes of every sample: footprints extruded, relief applied to the top faces."""
    world = World(scene)
    out: list[SampleMesh] = []
    for index, sample in enumerate(scene.samples):
        polygon = Polygon(sample.footprint_xy_mm)
        mesh = trimesh.creation.extrude_polygon(polygon, height=sample.height_mm)
        mesh.apply_translation([0.0, 0.0, sample.base_z_mm])
        if sample.relief is not None:
            refined = trimesh.remesh.subdivide_to_size(
                mesh.vertices, mesh.faces, max_edge=relief_edge_mm
            )
            vertices = np.asarray(refined[0], dtype=np.float64).copy()
            faces = np.asarray(refined[1])
            top = np.isclose(vertices[:, 2], sample.top_z_mm)
            vertices[top, 2] = world.top_height(index, vertices[top, :2])
            mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        material = scene.materials[sample.material]
        out.append(SampleMesh(sample.name, sample.material, mesh, material.color_rgb))
    return out


def workspace_edges(travel_mm: tuple[float, float, float]) -> np.ndarray:
    """The 12 edges of the travel box as line segments (12, 2, 3), mm."""
    x, y, z = travel_mm
    corners = np.array(
        [[0, 0, 0], [x, 0, 0], [x, y, 0], [0, y, 0], [0, 0, z], [x, 0, z], [x, y, z], [0, y, z]],
        dtype=np.float64,
    )
    pairs = [
        (0, 1),
        (1, 2),
        (2, 3),
        (3, 0),
        (4, 5),
        (5, 6),
        (6, 7),
        (7, 4),
        (0, 4),
        (1, 5),
        (2, 6),
        (3, 7),
    ]
    return np.stack([corners[[a, b]] for a, b in pairs])

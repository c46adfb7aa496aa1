"""Preview pictures of a mesh from a camera: Embree ray casts, Lambert shading, texture through the UVs.

For docs, reports and quick looks without Blender; not a renderer for science.
"""

from __future__ import annotations

import numpy as np

from ..geometry import PinholeCamera


def render_mesh(vertices: np.ndarray, faces: np.ndarray, camera: PinholeCamera, uv: np.ndarray | None = None,
                texture: np.ndarray | None = None, colour=(200, 190, 170), background=(255, 255, 255),
                ambient: float = 0.35) -> np.ndarray:
    """An RGB uint8 picture of the mesh as ``camera`` sees it, lit from the camera."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces, np.int64), process=False)
    h, w = camera.height, camera.width
    rows, cols = np.mgrid[0:h, 0:w]
    dirs = camera.pixel_rays(rows.ravel().astype(float), cols.ravel().astype(float))
    origins = np.broadcast_to(camera.center, dirs.shape)
    tri, ray, loc = mesh.ray.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
    img = np.empty((h * w, 3), np.float64)
    img[:] = background
    if len(tri):
        n = mesh.face_normals[tri]
        lambert = np.abs(np.einsum("ij,ij->i", n, -dirs[ray]))
        shade = ambient + (1 - ambient) * lambert
        if uv is not None and texture is not None:
            bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
            st = np.einsum("ij,ijk->ik", bary, np.asarray(uv)[mesh.faces[tri]])
            th, tw = texture.shape[:2]
            x = np.clip((st[:, 0] * tw).astype(int), 0, tw - 1)
            y = np.clip(((1.0 - st[:, 1]) * th).astype(int), 0, th - 1)  # OpenGL v up
            base = texture[y, x, :3].astype(np.float64)
        else:
            base = np.array(colour, np.float64)[None]
        img[ray] = base * shade[:, None]
    return np.clip(img, 0, 255).astype(np.uint8).reshape(h, w, 3)

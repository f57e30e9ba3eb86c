"""The rendering peer of `cargo bench --bench render_peer`: pyrender (PyPI) on Mesa's EGL
(llvmpipe, the same CPU rasteriser family as simgap's lavapipe) renders a procedural
corridor — floor, ceiling, two walls and 60 door and panel boxes — at 256², RGB and depth,
from FRAMES poses along the corridor, after a warm-up frame. Writes the mesh as GLB for
simgap to render the same geometry, and prints one JSON line: frames, seconds, fps.

    PYOPENGL_PLATFORM=egl EGL_PLATFORM=surfaceless python pyrender_corridor.py OUT_DIR FRAMES
"""
import json
import os
import sys
import time

import numpy as np
import pyrender
import trimesh

out, frames = sys.argv[1], int(sys.argv[2])
parts = [
    trimesh.creation.box((2.0, 0.05, 40.0), trimesh.transformations.translation_matrix((0, 0, -20))),
    trimesh.creation.box((2.0, 0.05, 40.0), trimesh.transformations.translation_matrix((0, 2.7, -20))),
    trimesh.creation.box((0.05, 2.7, 40.0), trimesh.transformations.translation_matrix((-1.0, 1.35, -20))),
    trimesh.creation.box((0.05, 2.7, 40.0), trimesh.transformations.translation_matrix((1.0, 1.35, -20))),
]
for k in range(60):
    side = -0.97 if k % 2 == 0 else 0.97
    parts.append(trimesh.creation.box((0.04, 2.1, 0.9), trimesh.transformations.translation_matrix((side, 1.05, -0.6 * k - 1.0))))
mesh = trimesh.util.concatenate(parts)
mesh.export(os.path.join(out, "corridor.glb"))
scene = pyrender.Scene(ambient_light=(0.3, 0.3, 0.3))
scene.add(pyrender.Mesh.from_trimesh(mesh, smooth=False))
scene.add(pyrender.DirectionalLight(intensity=3.0), pose=trimesh.transformations.rotation_matrix(-0.8, (1, 0, 0)))
camera = pyrender.PerspectiveCamera(yfov=np.deg2rad(80.0), aspectRatio=1.0)
node = scene.add(camera, pose=np.eye(4))
renderer = pyrender.OffscreenRenderer(256, 256)


def pose(i):
    p = np.eye(4)
    p[:3, 3] = (0.0, 1.1, -0.3 * i)
    return p


scene.set_pose(node, pose(0))
renderer.render(scene)
start = time.perf_counter()
for i in range(frames):
    scene.set_pose(node, pose(i))
    color, depth = renderer.render(scene)
seconds = time.perf_counter() - start
print(json.dumps({"frames": frames, "seconds": seconds, "fps": frames / seconds, "triangles": int(len(mesh.faces))}))

"""The IfcOpenShell peer of `cargo bench --bench ifc`.

    python3 ifcopenshell_geometry.py FILE

Opens FILE with ifcopenshell, meshes every product through its geometry iterator (world
coordinates, 2 threads, openings subtracted as by default) and prints one JSON line: the
seconds to open and to mesh, the shapes and triangles produced, and the process's peak
resident memory.
"""
import json
import multiprocessing
import resource
import sys
import time

import ifcopenshell
import ifcopenshell.geom

path = sys.argv[1]
t = time.perf_counter()
model = ifcopenshell.open(path)
opened = time.perf_counter() - t
settings = ifcopenshell.geom.settings()
settings.set("use-world-coords", True)
iterator = ifcopenshell.geom.iterator(settings, model, min(2, multiprocessing.cpu_count()))
shapes = triangles = 0
if iterator.initialize():
    while True:
        shape = iterator.get()
        shapes += 1
        triangles += len(shape.geometry.faces) // 3
        if not iterator.next():
            break
meshed = time.perf_counter() - t - opened
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"peer": "IfcOpenShell " + ifcopenshell.version, "open_s": round(opened, 3), "mesh_s": round(meshed, 3), "shapes": shapes, "triangles": triangles, "peak_rss_mib": round(peak)}))

"""`make bench`: nbf_addon.bench plus what needs Blender (mathutils BVHTree, a Cycles AO bake).

    .venv/bin/python benchmarks/run.py [--quick] [--out out/bench]
"""
import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]  # tests/blender_scene.py builds the scene in bpy

import bpy  # noqa: E402  (also makes mathutils importable)

from nbf_addon import bench  # noqa: E402


def cycles_ao_seconds(size: int, samples: int) -> float:
    import blender_scene

    bpy.ops.wm.read_factory_settings(use_empty=True)
    recv, _ = blender_scene.default_scene()
    scene = bpy.context.scene
    scene.render.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = False
    scene.render.threads_mode = 'FIXED'
    scene.render.threads = 2
    image = bpy.data.images.new("ao", size, size, float_buffer=True)
    mat = recv[0].material_slots[0].material
    node = mat.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = image
    mat.node_tree.nodes.active = node
    scene.render.bake.margin = 0
    t0 = time.perf_counter()
    bpy.ops.object.bake(type='AO')
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="out/bench")
    a = ap.parse_args()
    report = bench.run_core(a.quick)
    # BVHTree: one Python call per ray, so a small bake
    other, _ = bench.bake_once(32, 16, threads=1, backend="bvhtree")
    report["bake_other"] = [other]
    size, n = (64, 32) if a.quick else (256, 32)
    samples = 64 if a.quick else 512
    nbf_row = next(r for r in report["bake"] if r["threads"] == 2 and r["scene"] == "default")
    report["cycles_ao"] = {"texture_size": size, "samples": samples, "seconds": cycles_ao_seconds(size, samples),
                           "nbf_seconds": nbf_row["seconds"], "nbf_rays_per_texel": nbf_row["rays"] / size ** 2}
    bench.write(report, a.out)
    print(bench.markdown(report))


if __name__ == "__main__":
    main()

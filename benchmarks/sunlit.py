"""Sunlit scenes against a converged Cycles bake: REFERENCE and one-click NEURAL at the defaults.

Two cases the suite's scenes do not cover:
- plane: the default plane and its three occluders under a built-in sky with a 1.5 degree sun of
  4000 and a warm patch (nbf_addon.scenes.sun_sky);
- torus: a low-poly, flat-shaded torus shadowing itself under a low sun (a bundled HDRI, rotated
  so that its sun stands 12 degrees high);
- glossy: the plane as a GGX Glossy BSDF of roughness 0.3 under the same sky, against Cycles'
  GLOSSY bake toward the camera (`--cases glossy`).

Each is baked by Cycles (DIFFUSE, or GLOSSY, {DIRECT, COLOR}, no denoising or adaptive sampling) and by NBF's
operators with Sun Shadows Traced and Direction Cells. The error is the relative RMSE over texels
two or more from a UV border. Prints a table and writes sunlit.json under --out.

    .venv/bin/python benchmarks/sunlit.py [--quick] [--hdri sunrise] [--out out/bench]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bpy  # noqa: E402

from nbf_addon import envmap, io, scenes, sphere  # noqa: E402
from nbf_addon.raster import erode  # noqa: E402
from nbf_addon.shade import relative_rmse  # noqa: E402


def extension():
    """The repository imported as the package `nbf`, as Blender imports an extension."""
    import importlib

    parent = tempfile.mkdtemp(prefix="nbf-ext-")
    os.symlink(ROOT, os.path.join(parent, "nbf"))
    sys.path.insert(0, parent)
    ext = importlib.import_module("nbf")
    ext.register()
    return ext


def mesh_object(mesh: scenes.MeshData):
    me = bpy.data.meshes.new(mesh.name)
    me.from_pydata(mesh.vertices.tolist(), [], mesh.triangles.tolist())
    if mesh.uv is not None:
        me.uv_layers.new(name="UVMap").uv.foreach_set("vector", mesh.uv.reshape(-1).astype(np.float32))
    me.polygons.foreach_set("use_smooth", [mesh.smooth] * len(me.polygons))
    me.update()
    obj = bpy.data.objects.new(mesh.name, me)
    bpy.context.scene.collection.objects.link(obj)
    mat = bpy.data.materials.new(f"{mesh.name} material")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.remove(nt.nodes["Principled BSDF"])
    diffuse = nt.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (*mesh.albedo, 1.0)
    nt.links.new(diffuse.outputs["BSDF"], nt.nodes["Material Output"].inputs["Surface"])
    me.materials.append(mat)
    return obj


def world(image, rotation):
    """Texture Coordinate (Generated) -> Mapping (POINT, rotation) -> Environment Texture
    (docs/conventions.md, *Rotation*)."""
    w = bpy.data.worlds.new("sunlit")
    bpy.context.scene.world = w
    w.use_nodes = True
    nt = w.node_tree
    coord, mapping, env = (nt.nodes.new(t) for t in ("ShaderNodeTexCoord", "ShaderNodeMapping",
                                                     "ShaderNodeTexEnvironment"))
    mapping.vector_type = 'POINT'
    mapping.inputs["Rotation"].default_value = rotation
    env.image = image
    nt.links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
    nt.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    nt.links.new(env.outputs["Color"], nt.nodes["Background"].inputs["Color"])


def make_glossy(obj, roughness=0.3):
    """obj's material as a GGX Glossy BSDF, seen from a camera that Cycles' GLOSSY bake uses."""
    nt = obj.material_slots[0].material.node_tree
    nt.nodes.remove(nt.nodes["Diffuse BSDF"])
    g = nt.nodes.new("ShaderNodeBsdfGlossy")
    g.distribution = 'GGX'
    g.inputs["Roughness"].default_value = roughness
    g.inputs["Color"].default_value = (0.9, 0.7, 0.5, 1.0)
    nt.links.new(g.outputs["BSDF"], nt.nodes["Material Output"].inputs["Surface"])
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    bpy.context.scene.collection.objects.link(cam)
    cam.location = (0.5, -6.0, 4.0)
    bpy.context.scene.camera = cam
    bpy.context.scene.render.bake.view_from = 'ACTIVE_CAMERA'


def cycles_bake(obj, size, samples, bake_type='DIFFUSE'):
    scene = bpy.context.scene
    scene.render.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    image = bpy.data.images.new("cycles_bake", size, size, alpha=True, float_buffer=True)
    mat = obj.material_slots[0].material
    node = mat.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = image
    mat.node_tree.nodes.active = node
    bake = scene.render.bake
    bake.margin, bake.use_clear, bake.target = 0, True, 'IMAGE_TEXTURES'
    for o in scene.objects:
        o.select_set(o == obj)
    bpy.context.view_layer.objects.active = obj
    t0 = time.perf_counter()
    bpy.ops.object.bake(type=bake_type, pass_filter={'DIRECT', 'COLOR'})
    seconds = time.perf_counter() - t0
    px = np.empty(size * size * 4, np.float32)
    image.pixels.foreach_get(px)
    mat.node_tree.nodes.remove(node)
    bpy.data.images.remove(image)
    return px.reshape(-1, 4), seconds


def sun_rotation(equirect, elevation_deg: float) -> tuple:
    """An XYZ Euler rotation under which the map's brightest pixel lights from `elevation_deg`
    above the horizon (the map's sun, turned about the X axis)."""
    lum = equirect @ envmap.LUMINANCE
    r, c = np.unravel_index(np.argmax(lum), lum.shape)
    h, w = lum.shape
    q = sphere.equirect_to_direction((c + 0.5) / w, 1.0 - (r + 0.5) / h)
    best = None
    for rx in np.linspace(-np.pi, np.pi, 721):
        d = q @ sphere.euler_xyz_matrix((rx, 0.0, 0.0))  # world direction R^T q
        err = abs(np.degrees(np.arcsin(d[2])) - elevation_deg)
        if best is None or err < best[0]:
            best = (err, rx)
    return (float(best[1]), 0.0, 0.0)


def build(case: str, hdri: str, work: str):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if case in ("plane", "glossy"):
        receivers, occluders = scenes.default_scene()
        path = os.path.join(work, "sun_sky.exr")
        sky = scenes.sun_sky()
        io.write_exr(path, np.concatenate([sky, np.ones(sky.shape[:2] + (1,), np.float32)], axis=2))
        rotation = (0.0, 0.0, 0.4)
    else:
        receivers, occluders = [scenes.torus()], []
        path = envmap.bundled_hdri(hdri)
        rotation = sun_rotation(envmap.read_exr(path), 12.0)
    objs = [mesh_object(m) for m in receivers + occluders]
    image = bpy.data.images.load(path, check_existing=True)
    world(image, rotation)
    if case == "glossy":
        make_glossy(objs[0])
    return objs[0], image, rotation


def nbf_image(obj, size):
    px = np.empty(size * size * 4, np.float32)
    bpy.data.images[f"NBF_{obj.name}"].pixels.foreach_get(px)
    return px.reshape(-1, 4)


def timing(work: str, quick: bool) -> list[dict]:
    """Shade after a rotation set from a script, on the plane at 256^2 texels and the default
    direction resolution (the settled, exact pass: the light, the method, the traced sun and the
    texture written), median of 7 rotations, against a 64-sample Cycles rebake timed in the same
    run, and the accuracy of both against a converged Cycles bake of the last rotation."""
    size = 64 if quick else 256
    obj, image, rotation = build("plane", "", work)
    sc = bpy.context.scene
    sc.nbf.env_image, sc.nbf.texture_size, sc.nbf.direction_res = image, size, 32
    sc.nbf.cache_dir = os.path.join(work, "timing") + os.sep
    for o in sc.objects:
        o.select_set(o == obj)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    rows = []
    angles = [(0.0, 0.0, 0.4 + 0.3 * k) for k in range(8)]
    for method in ("REFERENCE",):
        sc.nbf.method = method
        sc.nbf.rotation = angles[0]
        assert bpy.ops.nbf.shade() == {'FINISHED'}  # the environment's one-time build
        times = []
        for r in angles[1:]:
            sc.nbf.rotation = r
            t0 = time.perf_counter()
            assert bpy.ops.nbf.shade() == {'FINISHED'}
            times.append((time.perf_counter() - t0) * 1e3)
        ms = float(np.median(times))
        px = nbf_image(obj, size)
        rows.append({"case": "timing", "method": method, "texture_size": size, "shade_ms": ms, "runs_ms": times})
        print(f"timing {method} {size}^2 texels, 32^2 directions: Shade after a rotation {ms:.0f} ms "
              f"(median of {len(times)})", flush=True)
    assert bpy.ops.nbf.show_own_material() == {'FINISHED'}  # Cycles bakes the material, not NBF's output
    bpy.context.scene.world.node_tree.nodes["Mapping"].inputs["Rotation"].default_value = angles[-1]
    inner = erode(px[:, 3].reshape(size, size) > 0.5, 2).ravel()
    converged, _ = cycles_bake(obj, size, 256 if quick else 1024)
    quick_bake, seconds = cycles_bake(obj, size, 64)
    rows.append({"case": "timing", "method": "CYCLES 64", "seconds": seconds,
                 "error": relative_rmse(quick_bake[inner, :3], converged[inner, :3])})
    rows[-2]["error"] = relative_rmse(px[inner, :3], converged[inner, :3])
    print(f"timing Cycles 64 samples: {seconds:.2f} s, {100 * rows[-1]['error']:.2f}% from converged; "
          f"Shade {100 * rows[-2]['error']:.2f}%; {1e3 * seconds / ms:.0f}x faster", flush=True)
    return rows


def run(cases=("plane", "torus"), hdri="sunrise", directions=(32, 64, 128), quick=False, neural=False,
        with_timing=False) -> dict:
    """The benchmark's rows, as main() prints them (make bench calls this)."""
    size, samples = (64, 256) if quick else (128, 1024)
    work = tempfile.mkdtemp(prefix="nbf-sunlit-")
    extension()
    rows = []
    for case in cases:
        obj, image, rotation = build(case, hdri, work)
        cycles, cycles_s = cycles_bake(obj, size, samples, 'GLOSSY' if case == "glossy" else 'DIFFUSE')
        sc = bpy.context.scene
        sc.nbf.env_image, sc.nbf.rotation, sc.nbf.texture_size = image, rotation, size
        sc.nbf.cache_dir = os.path.join(work, case) + os.sep
        for o in sc.objects:
            o.select_set(o == obj)
        bpy.context.view_layer.objects.active = obj
        inner = None
        for n in directions:
            sc.nbf.direction_res = n
            sc.nbf.method = 'REFERENCE'
            assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
            for mode in ("CELLS", "TRACED"):
                sc.nbf.sun_shadows = mode
                t0 = time.perf_counter()
                assert bpy.ops.nbf.shade() == {'FINISHED'}
                ms = (time.perf_counter() - t0) * 1e3
                px = nbf_image(obj, size)
                if inner is None:
                    inner = erode(px[:, 3].reshape(size, size) > 0.5, 2).ravel()
                err = relative_rmse(px[inner, :3], cycles[inner, :3])
                rows.append({"case": case, "method": "REFERENCE", "direction_res": n, "sun_shadows": mode,
                             "error": err, "shade_ms": ms})
                print(f"{case:6s} REFERENCE {n:4d}^2 {mode:7s} {100 * err:6.2f}%  (Shade {ms:.0f} ms)", flush=True)
        if neural and case != "glossy":  # (a glossy model is fitted toward one camera: issue #30)
            sc.nbf.direction_res = 32
            sc.nbf.sun_shadows = 'TRACED'
            sc.nbf.method = 'NEURAL'
            t0 = time.perf_counter()
            assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
            seconds = time.perf_counter() - t0
            px = nbf_image(obj, size)
            err = relative_rmse(px[inner, :3], cycles[inner, :3])
            rows.append({"case": case, "method": "NEURAL", "direction_res": 32, "sun_shadows": "TRACED",
                         "error": err, "one_click_s": seconds, "report": sc.nbf.last_report})
            print(f"{case:6s} NEURAL    {32:4d}^2 TRACED  {100 * err:6.2f}%  (one click {seconds:.0f} s)", flush=True)
        rows.append({"case": case, "method": "CYCLES", "samples": samples, "seconds": cycles_s})
        print(f"{case:6s} Cycles {samples} samples: {cycles_s:.1f} s", flush=True)
    if with_timing:
        rows += timing(work, quick)
    return {"texture_size": size, "cycles_samples": samples, "hdri": hdri, "rows": rows}


def markdown(result: dict) -> str:
    """The report's tables: error against the converged Cycles bake, and Shade's time."""
    lines = [f"## Sunlit scenes against Cycles ({result['texture_size']}² texels, Cycles {result['cycles_samples']} "
             f"samples; torus under {result['hdri']})", "",
             "| case | method | directions | Sun Shadows | relative RMSE | Shade / one click |", "| --- | --- | --- | --- | --- | --- |"]
    for r in result["rows"]:
        if r["case"] == "timing" or r["method"] == "CYCLES":
            continue
        when = f"{r['shade_ms']:.0f} ms" if "shade_ms" in r else f"{r['one_click_s']:.0f} s"
        lines.append(f"| {r['case']} | {r['method']} | {r['direction_res']}² | {r['sun_shadows']} | "
                     f"{100 * r['error']:.2f}% | {when} |")
    timed = [r for r in result["rows"] if r["case"] == "timing"]
    if timed:
        shade = next(r for r in timed if r["method"] == "REFERENCE")
        cyc = next(r for r in timed if r["method"].startswith("CYCLES"))
        lines += ["", f"Shade after a rotation set from a script, {shade['texture_size']}² texels, 32² directions, "
                      f"sun traced: {shade['shade_ms']:.0f} ms median ({100 * shade['error']:.2f}% from converged "
                      f"Cycles); a 64-sample Cycles rebake {cyc['seconds']:.2f} s ({100 * cyc['error']:.2f}%): "
                      f"{1e3 * cyc['seconds'] / shade['shade_ms']:.0f}x"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="256 Cycles samples (not converged), 64^2 texels")
    p.add_argument("--hdri", default="sunrise", help="the torus's bundled HDRI (default sunrise)")
    p.add_argument("--cases", nargs="*", default=["plane", "torus"])
    p.add_argument("--directions", nargs="+", type=int, default=[32, 64, 128])
    p.add_argument("--neural", action="store_true", help="also one-click Bake Neural Basis at the defaults")
    p.add_argument("--timing", action="store_true",
                   help="also time Shade after a rotation set from a script at 256^2 texels against a 64-sample "
                        "Cycles rebake")
    p.add_argument("--out", default="out/bench")
    a = p.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    result = run(a.cases, a.hdri, a.directions, a.quick, a.neural, a.timing)
    io.atomic_write_json(os.path.join(a.out, "sunlit.json"), result)
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

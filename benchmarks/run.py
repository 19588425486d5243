"""`make bench`: nbf_addon.bench plus what needs Blender (mathutils BVHTree, a Cycles AO bake).

    .venv/bin/python benchmarks/run.py [--quick] [--out out/bench]
"""
import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests"), os.path.dirname(os.path.abspath(__file__))]
# (tests/blender_scene.py builds the scene in bpy; sunlit.py and light_resample.py are beside this)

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


def cycles_rebake(size: int, samples_list, env: str = "night", rotation=(0.5, -0.4, 1.1), n: int = 64,
                  neural_epochs: int = 120) -> dict:
    """Cycles DIFFUSE {DIRECT, COLOR} rebakes at several sample counts against NBF relights.

    Errors are against the Cycles bake at the highest sample count (the converged reference) and,
    for NBF's methods, also against REFERENCE (the exact discrete integral at n^2 directions).
    """
    import blender_scene
    import numpy as np

    from nbf_addon import bases, envmap, sphere
    from nbf_addon.bake import BakeJob
    from nbf_addon.raster import erode
    from nbf_addon.shade import ReferenceShader, relative_rmse

    bpy.ops.wm.read_factory_settings(use_empty=True)
    recv, _ = blender_scene.default_scene()
    blender_scene.cycles_world(blender_scene.load_env(env), rotation)
    scene = bpy.context.scene
    scene.render.threads_mode = 'FIXED'
    scene.render.threads = 2
    rows, images = [], {}
    for samples in samples_list:
        t0 = time.perf_counter()
        images[samples] = blender_scene.cycles_diffuse_bake(recv[0], size, samples)[:, :3]
        rows.append({"method": f"Cycles {samples} spp", "seconds": time.perf_counter() - t0})
    converged = images[max(samples_list)]
    samples_, tris = bench.default_scene_samples(size)
    bake = BakeJob(samples_, tris, np.full((len(samples_.texel_index), 3), 0.8, np.float32), n).run()
    inner = erode(samples_.covered, 2).ravel()[samples_.texel_index]
    conv = converged[samples_.texel_index]
    for row, samples in zip(rows, samples_list):
        row["rel_rmse_vs_converged"] = relative_rmse(images[samples][samples_.texel_index][inner], conv[inner])
    img = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(env))).radiance
    light = envmap.equirect_to_octahedral(img, n, sphere.euler_xyz_matrix(rotation))
    reference = ReferenceShader(bake)
    exact = reference.shade(light)
    shaders = [("REFERENCE", reference), ("PCA 192", bases.PCAShader(bake, 192))]
    if bench._have_torch():
        from nbf_addon import neural

        t0 = time.perf_counter()
        model = neural.fit(bake, config=neural.FitConfig(epochs=neural_epochs))
        nn = neural.NeuralShader(bake, model)  # with its default sun core
        fit_s = time.perf_counter() - t0
        plain = neural.NeuralShader(bake, model, nn.latents, sun_core=0)  # the network alone
        shaders += [(f"NEURAL {nn.floats_used}", nn), (f"NEURAL {plain.floats_used} (Sun Core 0)", plain)]
    for name, shader in shaders:
        out = shader.shade(light)
        rows.append({"method": name, "seconds": bench.median_ms(lambda: shader.shade(light)) / 1e3,
                     "rel_rmse_vs_converged": relative_rmse(out[inner], conv[inner]),
                     "rel_rmse_vs_reference": relative_rmse(out, exact)})
        if name.startswith("NEURAL"):
            rows[-1]["precompute_s"] = fit_s
        if shader is nn:
            # what a rotation drag costs: the fast rotated light (the live pass) and the relight
            fast = envmap.FastRotation(img, n)
            rot = sphere.euler_xyz_matrix(rotation)
            fast_out = shader.shade(fast.light(rot))
            rows.append({"method": f"{name} + fast rotation",
                         "seconds": bench.median_ms(lambda: shader.shade(fast.light(rot))) / 1e3,
                         "rel_rmse_vs_converged": relative_rmse(fast_out[inner], conv[inner]),
                         "rel_rmse_vs_reference": relative_rmse(fast_out, exact)})
    out = {"texture_size": size, "env": env, "rotation": list(rotation), "direction_res": n, "rows": rows}
    if bench._have_torch():
        out["one_click"] = one_click_against_cycles(converged, env, rotation, size, neural_epochs)
    return out


def unchanged_rebake_seconds(size: int = 256, n: int = 32) -> dict:
    """Time of a second Bake Transport of an unchanged scene (it only extracts and hashes)."""
    import tempfile

    import blender_scene
    import conftest

    conftest.extension_module()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_scene.default_scene()
    scene = bpy.context.scene
    scene.nbf.texture_size, scene.nbf.direction_res = size, n
    scene.nbf.cache_dir = tempfile.mkdtemp(prefix="nbf-bench-") + "/"
    t0 = time.perf_counter()
    bpy.ops.nbf.bake_transport()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    bpy.ops.nbf.bake_transport()
    return {"texture_size": size, "direction_res": n, "first_s": first, "unchanged_s": time.perf_counter() - t0,
            "report": scene.nbf.last_report}


def material_change_seconds(size: int = 256, n: int = 32) -> dict:
    """A full re-shade after a material colour change: Bake Neural Basis writes the new albedo
    into the bake (no ray traced), re-trains and re-encodes nothing, and shades (NEURAL). The
    model is fitted for one epoch: the time does not depend on the weights."""
    import json
    import tempfile

    import blender_scene
    import conftest

    conftest.extension_module()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    recv, _ = blender_scene.default_scene()
    scene = bpy.context.scene
    scene.nbf.texture_size, scene.nbf.direction_res, scene.nbf.train_epochs = size, n, 1
    scene.nbf.env_image = blender_scene.load_env("sunset")
    scene.nbf.cache_dir = tempfile.mkdtemp(prefix="nbf-bench-") + "/"
    bpy.ops.nbf.bake_neural_basis()
    colour = recv[0].material_slots[0].material.node_tree.nodes["Diffuse BSDF"].inputs["Color"]
    times = []
    for k in range(5):
        colour.default_value = (0.3 + 0.1 * k, 0.5, 0.6, 1.0)
        t0 = time.perf_counter()
        bpy.ops.nbf.bake_neural_basis()
        times.append(time.perf_counter() - t0)
    with open(scene.nbf.last_report.rsplit("summary: ", 1)[-1]) as f:
        steps = json.load(f)["steps"]
    return {"texture_size": size, "direction_res": n, "median_s": sorted(times)[len(times) // 2], "runs_s": times,
            "steps": steps, "report": scene.nbf.last_report}


def one_click_against_cycles(converged, env: str, rotation, size: int, epochs: int) -> dict:
    """Bake Neural Basis at the default settings (direction_res 32) in the scene the Cycles bakes
    just used, against the converged Cycles bake; then again, unchanged (it re-bakes, re-trains and
    re-encodes nothing and only shades)."""
    import json
    import tempfile

    import blender_scene
    import conftest
    import numpy as np

    from nbf_addon.raster import erode
    from nbf_addon.shade import relative_rmse

    conftest.extension_module()
    scene = bpy.context.scene
    plane = bpy.data.objects["Plane"]
    for o in scene.objects:
        o.select_set(o == plane)
    bpy.context.view_layer.objects.active = plane
    scene.nbf.texture_size, scene.nbf.train_epochs = size, epochs
    scene.nbf.env_image = blender_scene.load_env(env)
    scene.nbf.rotation = rotation
    scene.nbf.cache_dir = tempfile.mkdtemp(prefix="nbf-bench-") + "/"
    t0 = time.perf_counter()
    bpy.ops.nbf.bake_neural_basis()
    first = time.perf_counter() - t0
    img = bpy.data.images[f"NBF_{plane.name}"]
    px = np.empty(size * size * 4, np.float32)
    img.pixels.foreach_get(px)
    px = px.reshape(-1, 4)
    samples, _ = bench.default_scene_samples(size)
    inner = erode(samples.covered, 2).ravel()[samples.texel_index]
    idx = samples.texel_index[inner]
    err = relative_rmse(px[idx, :3], converged[idx])
    t0 = time.perf_counter()
    bpy.ops.nbf.bake_neural_basis()
    again = time.perf_counter() - t0
    with open(scene.nbf.last_report.rsplit("summary: ", 1)[-1]) as f:
        summary = json.load(f)
    return {"texture_size": size, "direction_res": int(scene.nbf.direction_res), "epochs": epochs, "env": env,
            "first_s": first, "rel_rmse_vs_converged": err, "unchanged_s": again, "report": scene.nbf.last_report,
            "steps": summary["steps"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="out/bench")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)  # a bad folder fails now, not after the run
    report = bench.run_core(a.quick)
    stage = bench.stage
    # BVHTree: one Python call per ray, so a small bake
    other, _ = stage("BVHTree bake", bench.bake_once, 32, 16, threads=1, backend="bvhtree")
    report["bake_other"] = [other]
    size, n = (64, 32) if a.quick else (256, 32)
    samples = 64 if a.quick else 512
    nbf_row = next(r for r in report["bake"] if r["threads"] == 2 and r["scene"] == "default")
    report["cycles_ao"] = {"texture_size": size, "samples": samples,
                           "seconds": stage("Cycles AO bake", cycles_ao_seconds, size, samples),
                           "nbf_seconds": nbf_row["seconds"], "nbf_rays_per_texel": nbf_row["rays"] / size ** 2}
    report["unchanged_rebake"] = stage("one click, then unchanged", unchanged_rebake_seconds, 64 if a.quick else 256)
    if bench._have_torch():
        report["material_change"] = stage("colour change", material_change_seconds, 64 if a.quick else 256)
    report["cycles_rebake"] = stage("Cycles rebakes", cycles_rebake, 64 if a.quick else 128,
                                    (16, 64) if a.quick else (16, 64, 256, 1024, 4096),
                                    neural_epochs=5 if a.quick else 120)
    import light_resample
    import sunlit

    report["light_resample"] = stage("Shade's light", light_resample.run, "city", (32,) if a.quick else (32, 64, 128))
    report["sunlit"] = stage("sunlit scenes against Cycles", sunlit.run, ("plane",) if a.quick else ("plane", "torus"),
                             "sunrise", (32,) if a.quick else (32, 64, 128), a.quick, not a.quick, not a.quick)
    bench.write(report, a.out)
    extra = light_resample.markdown(report["light_resample"]) + "\n" + sunlit.markdown(report["sunlit"])
    with open(os.path.join(a.out, "report.md"), "a") as f:  # bench.write has just written it whole
        f.write("\n" + extra)
    print(bench.markdown(report))
    print(extra)


if __name__ == "__main__":
    main()

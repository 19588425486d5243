"""Benchmarks of the foundation: bake throughput and REFERENCE relight time (plain Python, no bpy).

`make bench` runs benchmarks/run.py, which adds what needs Blender (BVHTree, Cycles) and calls
`run_core` here. Every figure is a median of repeated runs inside one warm process.
"""
from __future__ import annotations

import os
import platform
import statistics
import time

import numpy as np

from . import envmap, io, scenes, sphere
from .bake import BakeJob
from .shade import ReferenceShader


def machine() -> dict:
    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__}


def median_ms(fn, repeat: int = 15, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def default_scene_samples(size: int, scene: str = "default"):
    receivers, occluders = {"cluttered": scenes.cluttered_scene, "sphere": scenes.sphere_scene}.get(
        scene, scenes.default_scene)()
    return receivers[0].rasterize(size), scenes.all_triangles(receivers + occluders)


def bake_once(size: int, n: int, threads: int, backend: str = "embreex", scene: str = "default") -> dict:
    samples, tris = default_scene_samples(size, scene)
    albedo = np.full((len(samples.texel_index), 3), 0.8, np.float32)
    t0 = time.perf_counter()
    result = BakeJob(samples, tris, albedo, n, threads=threads, backend=backend).run()
    seconds = time.perf_counter() - t0
    st = result.stats
    return {"scene": scene, "texture_size": size, "direction_res": n, "threads": st["threads"], "backend": st["backend"],
            "rays": st["rays"], "seconds": seconds, "mrays_per_s": st["rays"] / seconds / 1e6}, result


def bake_bench(size: int, n: int, repeat: int) -> list[dict]:
    bake_once(min(size, 64), n, threads=2)  # warm-up: page faults, Embree's first BVH build
    rows = []
    for scene in ("default", "cluttered"):
        for threads in (1, 2):
            runs = [bake_once(size, n, threads, scene=scene)[0] for _ in range(repeat)]
            rows.append(sorted(runs, key=lambda r: r["seconds"])[len(runs) // 2])  # the median run
    return rows


def relight_bench(sizes, n: int, env: str = "courtyard") -> list[dict]:
    equirect = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(env))).radiance
    rot = sphere.euler_xyz_matrix((0.4, -0.3, 1.2))
    resample_ms = median_ms(lambda: envmap.equirect_to_octahedral(equirect, n, rot), repeat=5, warmup=1)
    light = envmap.equirect_to_octahedral(equirect, n, rot)
    rows = []
    for size in sizes:
        _, result = bake_once(size, n, threads=2)
        shader = ReferenceShader(result)
        rows.append({"texture_size": size, "direction_res": n, "texels": result.n_texels,
                     "relight_ms": median_ms(lambda: shader.shade(light)),
                     "env_resample_ms": resample_ms})
    return rows


def methods_bench(texture_size: int = 64, n: int = 64, budgets=(16, 48, 192, 768), rotations: int = 3,
                  seed: int = 2022, receiver: str = "default") -> list[dict]:
    """Error and relight time of every basis against REFERENCE, on the evaluation HDRIs (measured only)."""
    from . import bases, datasets

    samples, tris = default_scene_samples(texture_size, receiver)
    albedo = np.full((len(samples.texel_index), 3), 0.8, np.float32)
    bake = BakeJob(samples, tris, albedo, n).run()
    reference = ReferenceShader(bake)
    rng = np.random.default_rng(seed)
    lights = []
    for name in envmap.EVALUATION_HDRIS:
        img = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(name))).radiance
        for k in range(rotations):
            lights.append((name, k, envmap.equirect_to_octahedral(img, n, datasets.random_rotation(rng))))
    refs = [reference.shade(light) for _, _, light in lights]
    rows = [{"scene": receiver, "env": name, "rotation": k, "method": "REFERENCE", "floats_per_texel": n * n // 32,
             "relight_ms": median_ms(lambda: reference.shade(lights[0][2]), repeat=10), "precompute_s": 0.0,
             "rel_rmse": 0.0} for name, k, _ in lights[:1]]
    for method in ("SH", "HAAR", "PCA"):
        for budget in budgets:
            t0 = time.perf_counter()
            shader = bases.make_shader(method, bake, budget)
            precompute = time.perf_counter() - t0
            ms = median_ms(lambda: shader.shade(lights[0][2]), repeat=10)
            for (name, k, light), ref in zip(lights, refs):
                rows.append({"scene": receiver, "env": name, "rotation": k, "method": method,
                             "floats_per_texel": shader.floats_used, "relight_ms": ms, "precompute_s": precompute,
                             "rel_rmse": relative_rmse(shader.shade(light), ref)})
    return rows


def glossy_methods_bench(texture_size: int = 64, n: int = 64, roughness: float = 0.4, budgets=(16, 48, 192, 768),
                         rotations: int = 3, seed: int = 2022, camera=(0.5, -6.0, 4.0),
                         receiver: str = "default") -> list[dict]:
    """A receiver (the plane, or the sphere) as a GGX Glossy BSDF seen from a camera: SH, Haar and
    PCA of the glossy transport against the exact TPI, on the evaluation HDRIs (measured only)."""
    from . import bases, datasets
    from .glossy import GlossyReferenceShader, GlossyTransport

    samples, tris = default_scene_samples(texture_size, receiver)
    m = len(samples.texel_index)
    bake = BakeJob(samples, tris, np.zeros((m, 3), np.float32), n, glossy_tint=np.ones((m, 3), np.float32),
                   roughness=np.full(m, roughness, np.float32)).run()
    exact = GlossyReferenceShader(bake, camera)
    source = GlossyTransport(exact)
    rng = np.random.default_rng(seed)
    lights = []
    for name in envmap.EVALUATION_HDRIS:
        img = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(name))).radiance
        for k in range(rotations):
            lights.append((name, k, envmap.equirect_to_octahedral(img, n, datasets.random_rotation(rng))))
    refs = [exact.shade(light) for _, _, light in lights]
    scene = f"{receiver} glossy r={roughness}"
    rows = [{"scene": scene, "env": lights[0][0], "rotation": 0, "method": "REFERENCE", "floats_per_texel": n * n // 32,
             "relight_ms": median_ms(lambda: exact.shade(lights[0][2]), repeat=10), "precompute_s": 0.0,
             "rel_rmse": 0.0}]
    for method in ("SH", "HAAR", "PCA"):
        for budget in budgets:
            t0 = time.perf_counter()
            shader = bases.make_shader(method, source, budget)
            precompute = time.perf_counter() - t0
            ms = median_ms(lambda: shader.shade(lights[0][2]), repeat=10)
            for (name, k, light), ref in zip(lights, refs):
                rows.append({"scene": scene, "env": name, "rotation": k, "method": method,
                             "floats_per_texel": shader.floats_used, "relight_ms": ms, "precompute_s": precompute,
                             "rel_rmse": relative_rmse(source.scatter(shader.shade(light)), ref)})
    return rows


def methods_table(rows: list[dict]) -> str:
    """Mean relative RMSE per method and budget, per evaluation HDRI."""
    envs = list(dict.fromkeys(r["env"] for r in rows))
    keys = list(dict.fromkeys((r["method"], r["floats_per_texel"]) for r in rows if r["method"] != "REFERENCE"))
    ref = [r for r in rows if r["method"] == "REFERENCE"]
    lines = ["| method | floats/texel | " + " | ".join(envs) + " | relight ms |",
             "| --- | --- | " + " | ".join("---" for _ in envs) + " | --- |"]
    if ref:
        lines.append(f"| REFERENCE | {ref[0]['floats_per_texel']} (bits) | " + " | ".join("0%" for _ in envs)
                     + f" | {ref[0]['relight_ms']:.2f} |")
    for method, floats in keys:
        sel = [r for r in rows if r["method"] == method and r["floats_per_texel"] == floats]
        cells = [f"{100 * np.mean([r['rel_rmse'] for r in sel if r['env'] == e]):.1f}%" for e in envs]
        lines.append(f"| {method} | {floats} | " + " | ".join(cells) + f" | {sel[0]['relight_ms']:.2f} |")
    return "\n".join(lines)


def relative_rmse(a, b):
    from .shade import relative_rmse as rel

    return rel(a, b)


def live_bench(size: int = 256, ns=(32, 64), env: str = "city") -> list[dict]:
    """What a rotation drag costs: the fast rotated light plus a PCA-192 relight, warm medians."""
    from . import bases

    equirect = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(env))).radiance
    rot = sphere.euler_xyz_matrix((0.4, -0.3, 1.2))
    rows = []
    for n in ns:
        _, result = bake_once(size, n, threads=2)
        fast = envmap.FastRotation(equirect, n)
        pca = bases.PCAShader(result, 192)
        light = fast.light(rot)
        rotate_ms = median_ms(lambda: fast.light(rot))
        shade_ms = median_ms(lambda: pca.shade(light))
        rows.append({"texture_size": size, "direction_res": n, "rotate_ms": rotate_ms, "pca192_shade_ms": shade_ms,
                     "total_ms": rotate_ms + shade_ms})
    return rows


def run_core(quick: bool = False) -> dict:
    if quick:
        return {"machine": machine(), "quick": True,
                "bake": bake_bench(64, 32, repeat=1), "relight": relight_bench([64, 128], 32),
                "methods": methods_bench(32, 32, budgets=(16, 192), rotations=1)
                + glossy_methods_bench(32, 32, budgets=(16, 192), rotations=1, receiver="sphere"),
                "live": live_bench(64, ns=(32,))}
    return {"machine": machine(), "quick": False,
            "bake": bake_bench(256, 32, repeat=3),
            "bake_large": bake_once(512, 64, threads=2)[0],
            "relight": relight_bench([128, 256], 32),
            "methods": methods_bench() + methods_bench(receiver="sphere")
            + glossy_methods_bench() + glossy_methods_bench(receiver="sphere")
            + glossy_methods_bench(receiver="sphere", roughness=0.2),
            "live": live_bench()}


def markdown(report: dict) -> str:
    lines = [f"# NBF benchmark{' (quick)' if report.get('quick') else ''}", "",
             f"Machine: {report['machine']}", "", "## Bake", "",
             "| scene | texels | directions | threads | rays | seconds | M rays/s (whole bake) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    bakes = list(report["bake"]) + ([report["bake_large"]] if "bake_large" in report else [])
    for r in bakes + report.get("bake_other", []):
        lines.append(f"| {r['scene']} | {r['texture_size']}² | {r['direction_res']}² | {r['threads']} ({r['backend']}) | "
                     f"{r['rays'] / 1e6:.1f} M | {r['seconds']:.2f} | {r['mrays_per_s']:.2f} |")
    if "cycles_ao" in report:
        c = report["cycles_ao"]
        lines += ["", f"Cycles AO bake of the same {c['texture_size']}² texture at {c['samples']} samples: "
                      f"{c['seconds']:.2f} s (NBF: {c['nbf_seconds']:.2f} s for {c['nbf_rays_per_texel']:.0f} "
                      "rays a texel)"]
    lines += ["", "## REFERENCE relight (warm, median of 15)", "",
              "| texels | directions | relight ms | environment resample ms |", "| --- | --- | --- | --- |"]
    for r in report["relight"]:
        lines.append(f"| {r['texture_size']}² | {r['direction_res']}² | {r['relight_ms']:.1f} | "
                     f"{r['env_resample_ms']:.0f} |")
    if report.get("cycles_rebake"):
        c = report["cycles_rebake"]
        top = max(int(r["method"].split()[1]) for r in c["rows"] if r["method"].startswith("Cycles"))
        lines += ["", f"## Relight against a Cycles rebake ({c['texture_size']}² texels, {c['env']}, "
                      f"{c['direction_res']}² directions; converged = Cycles {top} spp)", "",
                  "| method | seconds | rel. RMSE vs converged Cycles | rel. RMSE vs REFERENCE |",
                  "| --- | --- | --- | --- |"]
        for r in c["rows"]:
            ref = f"{100 * r['rel_rmse_vs_reference']:.2f}%" if "rel_rmse_vs_reference" in r else ""
            lines.append(f"| {r['method']} | {r['seconds']:.4g} | {100 * r['rel_rmse_vs_converged']:.2f}% | {ref} |")
    if report.get("live"):
        lines += ["", "## Live rotation (fast rotated light + PCA-192 relight, warm, median of 15)", "",
                  "| texels | directions | rotate ms | PCA-192 shade ms | total ms |", "| --- | --- | --- | --- | --- |"]
        for r in report["live"]:
            lines.append(f"| {r['texture_size']}² | {r['direction_res']}² | {r['rotate_ms']:.1f} | "
                         f"{r['pca192_shade_ms']:.1f} | {r['total_ms']:.1f} |")
    if report.get("methods"):
        lines += ["", "## Bases against REFERENCE (evaluation HDRIs, mean relative RMSE over rotations)"]
        for scene in dict.fromkeys(r["scene"] for r in report["methods"]):
            lines += ["", f"### {scene}", "", methods_table([r for r in report["methods"] if r["scene"] == scene])]
    return "\n".join(lines) + "\n"


def write(report: dict, out: str) -> None:
    os.makedirs(out, exist_ok=True)
    io.atomic_write_json(os.path.join(out, "report.json"), report)
    with io.atomic_path(os.path.join(out, "report.md")) as tmp:
        with open(tmp, "w") as f:
            f.write(markdown(report))


def main(quick: bool = False, out: str = "out/bench") -> int:
    report = run_core(quick)
    write(report, out)
    print(markdown(report))
    return 0

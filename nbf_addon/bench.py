"""Benchmarks of the foundation: bake throughput and REFERENCE relight time (plain Python, no bpy).

`make bench` runs benchmarks/run.py, which adds what needs Blender (BVHTree, Cycles) and calls
`run_core` here. Every figure is a median of repeated runs inside one warm process.
"""
from __future__ import annotations

import copy
import os
import platform
import statistics
import sys
import time

import numpy as np

from . import envmap, io, scenes, sphere
from .bake import BakeJob
from .shade import ReferenceShader, relative_rmse, to_texture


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


def evaluation_rotations(rotations: int, seed: int = 2022, names=envmap.EVALUATION_HDRIS) -> list:
    """(env, k, rotation matrix) of `evaluation_lights`, the same seeded draws."""
    from . import datasets

    rng = np.random.default_rng(seed)
    return [(name, k, datasets.random_rotation(rng)) for name in names for k in range(rotations)]


def evaluation_lights(n: int, rotations: int, seed: int = 2022, names=envmap.EVALUATION_HDRIS) -> list:
    """(env, k, light) for the evaluation HDRIs at seeded random rotations: measured only, never fitted.
    `names=envmap.TRAINING_HDRIS` gives the lights that settings may be chosen on."""
    images = {}
    lights = []
    for name, k, rotation in evaluation_rotations(rotations, seed, names):
        if name not in images:
            images[name] = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(name))).radiance
        lights.append((name, k, envmap.equirect_to_octahedral(images[name], n, rotation)))
    return lights


class _Full:
    """A basis shader over glossy texels, returning radiance for every texel of the bake."""

    def __init__(self, shader, source):
        self.shader, self.source, self.floats_used = shader, source, shader.floats_used

    def shade(self, light):
        return self.source.scatter(self.shader.shade(light))


def _have_torch() -> bool:
    import importlib.util

    return importlib.util.find_spec("torch") is not None


def _neural_maker(source, kind: str, epochs: int):
    """NEURAL at its fixed 192-float latent (glossy: and its lobe core's 32 visibility bits, one
    float) and its sun core's visibility bits (direction_res^2 / 32 floats): fit the scene model
    (the per-scene fine-tune), then encode. `_method_rows` also lists it without the sun core."""
    if not _have_torch():
        return None
    from . import neural

    def make():
        shader = neural.NeuralShader(source, neural.fit(source, kind, neural.FitConfig(epochs=epochs)))
        # the sun core's transposed bits belong to the precompute, as the decoded variant's planes
        # belong to that one's
        if shader._sun is not None:
            shader._sun._planes()
        return _Full(shader, source) if kind == "glossy" else shader

    return make


def _method_rows(scene: str, bake, exact, make, lights, budgets, keep_images: dict | None = None,
                 neural_make=None, methods=("SH", "HAAR", "PCA", "SG")) -> list[dict]:
    from . import metrics

    def texture(radiance):
        return to_texture(bake, radiance)[..., :3]

    refs = [exact.shade(light) for _, _, light in lights]
    ref_tex = [texture(r) for r in refs]
    n = bake.direction_res
    rows = [{"scene": scene, "env": lights[0][0], "rotation": 0, "method": "REFERENCE", "variant": "",
             "floats_per_texel": n * n // 32, "relight_ms": median_ms(lambda: exact.shade(lights[0][2]), repeat=10),
             "precompute_s": 0.0, "rel_rmse": 0.0, "dssim": 0.0, "flip": 0.0}]
    if keep_images is not None:
        keep_images[(scene, "REFERENCE")] = ref_tex[0]
    runs = [(m, b) for m in methods for b in budgets]
    if neural_make is not None:
        runs.append(("NEURAL", 192))
    shaders = []
    for method, budget in runs:
        t0 = time.perf_counter()
        shader = neural_make() if method == "NEURAL" else make(method, budget)
        shaders.append((method, budget, shader, time.perf_counter() - t0))
        inner = getattr(shader, "shader", shader)  # a glossy shader's, inside its _Full
        if method == "NEURAL":
            shader.variant = "sun core" if getattr(inner, "_sun", None) is not None and inner.sun_core else "no sun core"
        if method == "NEURAL" and shader.variant == "sun core":
            # the same model with its sun core read off the latent (no bits: 192 floats, 193 glossy),
            # and without a sun core (the network alone, as many floats)
            fitted = shaders[-1][3]  # the fit and the terms, which the variants share
            for variant, setting in (("sun core decoded", {"sun_visibility": "DECODED"}), ("no sun core", {"sun_core": 0})):
                other = copy.copy(inner)
                for attr, value in setting.items():
                    setattr(other, attr, value)
                start = time.perf_counter()
                if variant == "sun core decoded":  # its visibility planes, worked out once a shader
                    other.decoded_planes()
                wrapped = other if inner is shader else _Full(other, shader.source)
                wrapped.variant = variant
                shaders.append((method, budget, wrapped, fitted + time.perf_counter() - start))
    for method, budget, shader, precompute in shaders:
        ms = median_ms(lambda: shader.shade(lights[0][2]), repeat=10)
        for i, ((name, k, light), ref) in enumerate(zip(lights, refs)):
            est = shader.shade(light)
            tex = texture(est)
            rows.append({"scene": scene, "env": name, "rotation": k, "method": method,
                         "variant": getattr(shader, "variant", ""),
                         "floats_per_texel": shader.floats_used, "relight_ms": ms, "precompute_s": precompute,
                         "rel_rmse": relative_rmse(est, ref), "dssim": metrics.dssim(tex, ref_tex[i]),
                         "flip": metrics.flip(tex, ref_tex[i])})
            if keep_images is not None and i == 0 and budget == 192 and (scene, method) not in keep_images:
                keep_images[(scene, method)] = tex  # NEURAL's: the default's (the first)
    return rows


def methods_bench(texture_size: int = 64, n: int = 64, budgets=(16, 48, 192, 768), rotations: int = 3,
                  seed: int = 2022, receiver: str = "default", keep_images: dict | None = None,
                  neural_epochs: int = 120) -> list[dict]:
    """Error and relight time of every basis against REFERENCE, on the evaluation HDRIs (measured only)."""
    from . import bases

    samples, tris = default_scene_samples(texture_size, receiver)
    albedo = np.full((len(samples.texel_index), 3), 0.8, np.float32)
    bake = BakeJob(samples, tris, albedo, n).run()
    return _method_rows(receiver, bake, ReferenceShader(bake), lambda m, f: bases.make_shader(m, bake, f),
                        evaluation_lights(n, rotations, seed), budgets, keep_images,
                        _neural_maker(bake, "diffuse", neural_epochs))


def glossy_methods_bench(texture_size: int = 64, n: int = 64, roughness: float = 0.4, budgets=(16, 48, 192, 768),
                         rotations: int = 3, seed: int = 2022, camera=(0.5, -6.0, 4.0),
                         receiver: str = "default", keep_images: dict | None = None,
                         neural_epochs: int = 120) -> list[dict]:
    """A receiver (the plane, or the sphere) as a GGX Glossy BSDF seen from a camera: SH, Haar, PCA
    and SG of the glossy transport, and Haar as a triple product, against the exact TPI, on the
    evaluation HDRIs (measured only)."""
    from . import bases
    from .glossy import GlossyReferenceShader, GlossyTransport

    samples, tris = default_scene_samples(texture_size, receiver)
    m = len(samples.texel_index)
    bake = BakeJob(samples, tris, np.zeros((m, 3), np.float32), n, glossy_tint=np.ones((m, 3), np.float32),
                   roughness=np.full(m, roughness, np.float32)).run()
    exact = GlossyReferenceShader(bake, camera)
    source = GlossyTransport(exact)
    return _method_rows(f"{receiver} glossy r={roughness}", bake, exact,
                        lambda meth, f: _Full(bases.make_shader(meth, source, f), source),
                        evaluation_lights(n, rotations, seed), budgets, keep_images,
                        _neural_maker(source, "glossy", neural_epochs),
                        methods=("SH", "HAAR", "HAAR_TPI", "PCA", "SG"))  # HAAR_TPI: V and the BRDF slice apart


def write_figures(rows: list[dict], images: dict, out: str) -> None:
    """pareto.png: relight time against error, log-log, a curve per method and scene;
    grid.png: each scene's REFERENCE and 192-float textures with their error maps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes_ = list(dict.fromkeys(r["scene"] for r in rows))
    fig, axes = plt.subplots(1, len(scenes_), figsize=(4.2 * len(scenes_), 3.8), squeeze=False)
    for ax, scene in zip(axes[0], scenes_):
        for method in ("SH", "HAAR", "HAAR_TPI", "PCA", "SG", "NEURAL"):
            sel = [r for r in rows if r["scene"] == scene and r["method"] == method]
            if not sel:
                continue
            pts = sorted({(r["floats_per_texel"], r.get("variant", ""), r["relight_ms"]) for r in sel})
            err = [np.mean([r["rel_rmse"] for r in sel if (r["floats_per_texel"], r.get("variant", "")) == (f, v)])
                   for f, v, _ in pts]
            ax.plot([t for _, _, t in pts], err, "*" if method == "NEURAL" else "o-", ms=10 if method == "NEURAL" else 6,
                    label=method + (f" ({', '.join(str(f) for f, _, _ in pts)})" if method == "NEURAL" else ""))
        ref = [r for r in rows if r["scene"] == scene and r["method"] == "REFERENCE"]
        ax.axvline(ref[0]["relight_ms"], color="k", ls=":", label="REFERENCE")
        ax.set(xscale="log", yscale="log", xlabel="relight ms", ylabel="relative RMSE", title=scene)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with io.atomic_path(os.path.join(out, "pareto.png")) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)

    methods = ["REFERENCE", "SH", "HAAR", "PCA", "SG"] + [m for m in ("HAAR_TPI", "NEURAL") if any(r["method"] == m for r in rows)]
    fig, axes = plt.subplots(2 * len(scenes_), len(methods), figsize=(2.2 * len(methods), 2.2 * 2 * len(scenes_)),
                             squeeze=False)
    for i, scene in enumerate(scenes_):
        ref = images.get((scene, "REFERENCE"))
        if ref is None:
            continue
        p = np.percentile(ref, 99)
        exposure = 1.0 / p if p > 0 else 1.0
        for j, method in enumerate(methods):
            tex = images.get((scene, method))
            top, bottom = axes[2 * i, j], axes[2 * i + 1, j]
            for ax in (top, bottom):
                ax.set_xticks([])
                ax.set_yticks([])
            if tex is None:
                continue
            top.imshow(io.tonemap_srgb8(tex[::-1], exposure))
            top.set_title(f"{method}" + ("" if method == "REFERENCE" else " 192"), fontsize=8)
            err = np.abs(tex - ref).sum(axis=2) / max(float(ref.sum(axis=2).max()), 1e-12)
            bottom.imshow(err[::-1], cmap="magma", vmin=0, vmax=0.25)
        axes[2 * i, 0].set_ylabel(scene, fontsize=8)
    fig.tight_layout()
    with io.atomic_path(os.path.join(out, "grid.png")) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def methods_table(rows: list[dict]) -> str:
    """Mean relative RMSE per method and budget, per evaluation HDRI."""
    envs = list(dict.fromkeys(r["env"] for r in rows))
    keys = list(dict.fromkeys((r["method"], r["floats_per_texel"], r.get("variant", "")) for r in rows
                              if r["method"] != "REFERENCE"))
    ref = [r for r in rows if r["method"] == "REFERENCE"]
    lines = ["| method | floats/texel | " + " | ".join(envs) + " | DSSIM | FLIP | relight ms |",
             "| --- | --- | " + " | ".join("---" for _ in envs) + " | --- | --- | --- |"]
    if ref:
        lines.append(f"| REFERENCE | {ref[0]['floats_per_texel']} (bits) | " + " | ".join("0%" for _ in envs)
                     + f" | 0 | 0 | {ref[0]['relight_ms']:.2f} |")
    for method, floats, variant in keys:
        sel = [r for r in rows if (r["method"], r["floats_per_texel"], r.get("variant", "")) == (method, floats, variant)]
        cells = [f"{100 * np.mean([r['rel_rmse'] for r in sel if r['env'] == e]):.1f}%" for e in envs]
        lines.append(f"| {method}{f' ({variant})' if variant else ''} | {floats} | " + " | ".join(cells)
                     + f" | {np.mean([r['dssim'] for r in sel]):.4f} | {np.nanmean([r['flip'] for r in sel]):.3f}"
                     + f" | {sel[0]['relight_ms']:.2f} |")
    return "\n".join(lines)


def live_bench(size: int = 256, ns=(32, 64), env: str = "city") -> list[dict]:
    """What a rotation drag costs: the fast rotated light plus a PCA-192 or NEURAL relight, warm
    medians; and NEURAL's other path, the light latent rotated by the rotation network R
    (lightcode.LightCode.rotated: R and the sun's splat, projected by the relight without a
    decode) in place of the fast rotation. The
    NEURAL model here is fitted for one epoch only: its relight cost (192 + K floats a texel) does
    not depend on the weights, and its accuracy is measured in the methods tables."""
    from . import bases, lightcode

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
        radiance = pca.shade(light)
        row = {"texture_size": size, "texels": result.n_texels, "direction_res": n, "rotate_ms": rotate_ms,
               "pca192_shade_ms": shade_ms,
               "total_ms": rotate_ms + shade_ms,
               # the shaded texels into an RGBA texture with its UV borders dilated (shade.to_texture)
               "texture_ms": median_ms(lambda: to_texture(result, radiance))}
        if _have_torch():
            from . import neural

            model = neural.fit(result, config=neural.FitConfig(epochs=1, max_rows=4096))
            nn = neural.NeuralShader(result, model)
            row["neural_shade_ms"] = median_ms(lambda: nn.shade(light))
            row["neural_total_ms"] = rotate_ms + row["neural_shade_ms"]
            plain = copy.copy(nn)
            plain.sun_core = 0  # the network alone: what the sun core costs
            row["neural_no_sun_shade_ms"] = median_ms(lambda: plain.shade(light))
            decoded = copy.copy(nn)
            decoded.sun_visibility = "DECODED"  # the sun core's visibility off the latent: no bits read
            start = time.perf_counter()
            decoded.decoded_planes()  # worked out once a shader (a full decode), then read as the bits are
            row["neural_decoded_planes_s"] = time.perf_counter() - start
            row["neural_decoded_sun_shade_ms"] = median_ms(lambda: decoded.shade(light))
            row["neural_cached_floats"] = int(nn.dense.width)
        code = lightcode.LightCode(equirect, n)
        # as the live pass runs it: R's rotation, then NEURAL's relight projecting R's output
        # (RotatedLight.project) instead of a decoded map
        row["r_rotate_ms"] = median_ms(lambda: code.rotated(rot))
        if "neural_shade_ms" in row:
            rotated = code.rotated(rot)
            row["neural_r_shade_ms"] = median_ms(lambda: nn.shade(rotated))
            row["neural_r_total_ms"] = row["r_rotate_ms"] + row["neural_r_shade_ms"]
        rows.append(row)
    return rows


def equal_error_bench(texture_size: int = 64, n: int = 64, rotations: int = 3, neural_epochs: int = 120,
                      budgets=(16, 48, 96, 192, 256, 384, 512, 768, 1024, 1536, 2048, 3072, 4096, 6144,
                               8192),
                      tpi_budgets=(192, 384, 768, 1024, 1536, 2048, 2560, 3072, 4096, 6144, 8192, 16384)) -> list[dict]:
    """NEURAL against Haar at equal error: the smallest Haar budget whose mean error over the
    evaluation HDRIs is at most NEURAL's, and the relight times of both (warm medians). The
    budgets run up to every coefficient of a 64^2 map (8192 floats, exact), so that Haar reaches
    any error NEURAL has. On the glossy rows the same for Haar as a triple product (HAAR_TPI,
    `tpi_budgets`: up to 16384 floats, every coefficient of V and of the BRDF slice)."""
    from . import bases, neural
    from .glossy import GlossyReferenceShader, GlossyTransport

    lights = evaluation_lights(n, rotations)
    rows = []
    for receiver, glossy, roughness in (("default", False, 0), ("default", True, 0.4), ("sphere", True, 0.4),
                                        ("sphere", True, 0.2)):
        samples, tris = default_scene_samples(texture_size, receiver)
        m = len(samples.texel_index)
        if glossy:
            bake = BakeJob(samples, tris, np.zeros((m, 3), np.float32), n, glossy_tint=np.ones((m, 3), np.float32),
                           roughness=np.full(m, roughness, np.float32)).run()
            exact = GlossyReferenceShader(bake, (0.5, -6.0, 4.0))
            source = GlossyTransport(exact)
        else:
            bake = BakeJob(samples, tris, np.full((m, 3), 0.8, np.float32), n).run()
            exact, source = ReferenceShader(bake), bake
        scatter = getattr(source, "scatter", lambda r: r)
        refs = [exact.shade(light) for _, _, light in lights]

        def mean_error(shader):
            return float(np.mean([relative_rmse(scatter(shader.shade(light)), ref)
                                  for (_, _, light), ref in zip(lights, refs)]))

        nn = neural.NeuralShader(source, neural.fit(source, "glossy" if glossy else "diffuse",
                                                    neural.FitConfig(epochs=neural_epochs)))
        target = mean_error(nn)
        row = {"scene": f"{receiver}{f' glossy r={roughness}' if glossy else ''}", "neural_rel_rmse": target,
               "neural_relight_ms": median_ms(lambda: nn.shade(lights[0][2]))}
        def smallest(shader_class, tried) -> tuple:
            """(the budgets tried, smallest first, up to the first at NEURAL's error; its floats or
            None; its relight time over NEURAL's or None)."""
            runs = []
            for budget in tried:
                shader = shader_class(source, budget)
                err = mean_error(shader)
                runs.append({"floats_per_texel": shader.floats_used, "rel_rmse": err,
                             "relight_ms": median_ms(lambda: shader.shade(lights[0][2]), repeat=10)})
                if err <= target:
                    return runs, shader.floats_used, runs[-1]["relight_ms"] / row["neural_relight_ms"]
            return runs, None, None

        row["haar"], row["haar_equal_error_floats"], row["speedup_at_equal_error"] = smallest(bases.HaarShader, budgets)
        if glossy:  # and Haar as a triple product, where V and the BRDF slice are kept apart
            row["haar_tpi"], row["haar_tpi_equal_error_floats"], row["speedup_vs_haar_tpi"] = smallest(
                bases.HaarTPIShader, tpi_budgets)
        rows.append(row)
    return rows


def view_change_bench(size: int = 256, n: int = 32, scene: str = "default", glossy_core: int | None = None) -> dict:
    """A full re-shade after a camera move, glossy texels (GGX r = 0.4) at size^2: the V rho cos
    rows toward the new view, their latents and features (NEURAL) or projections (PCA), and the
    shade. The models are fitted for one epoch: the cost does not depend on the weights. scene
    "sphere" is a closed receiver, about half of whose texels face away from the camera.
    glossy_core: NEURAL's lobe core (default FitConfig's; 0: none)."""
    from . import bases, neural
    from .glossy import GlossyReferenceShader, GlossyTransport

    samples, tris = default_scene_samples(size, scene)
    m = len(samples.texel_index)
    bake = BakeJob(samples, tris, np.zeros((m, 3), np.float32), n, glossy_tint=np.ones((m, 3), np.float32),
                   roughness=np.full(m, 0.4, np.float32)).run()
    light = evaluation_lights(n, 1)[0][2]
    config = neural.FitConfig(epochs=1, max_rows=4096,
                              **({} if glossy_core is None else {"glossy_core": glossy_core}))
    model = neural.fit(GlossyTransport(GlossyReferenceShader(bake, (0.5, -6.0, 4.0))), "glossy", config)
    cams = iter([(0.5 + 0.01 * i, -6.0, 4.0) for i in range(1000)])
    out = {"scene": scene, "texture_size": size, "direction_res": n, "texels": m, "glossy_core": model.core}

    def reference():
        GlossyReferenceShader(bake, next(cams)).shade(light)

    def neural_reshade():
        neural.NeuralShader(GlossyTransport(GlossyReferenceShader(bake, next(cams)), cache=False), model).shade(light)

    def pca_reshade():  # the basis kept, the new rows projected on it
        src = GlossyTransport(GlossyReferenceShader(bake, next(cams)), cache=False)
        coeffs = np.concatenate([src.transport(a, min(src.n_texels, a + 4096)) @ pca.basis
                                 for a in range(0, src.n_texels, 4096)])
        coeffs @ (pca.basis.T @ light)

    pca = bases.PCAShader(GlossyTransport(GlossyReferenceShader(bake, (0.5, -6.0, 4.0))), 192)
    for name, fn in (("REFERENCE", reference), ("NEURAL", neural_reshade), ("PCA 192", pca_reshade)):
        out[f"{name}_ms"] = median_ms(fn, repeat=5, warmup=1)
    # and a relight of these glossy texels once the view is still: the latent terms and the lobe core
    held = neural.NeuralShader(GlossyTransport(GlossyReferenceShader(bake, next(cams)), cache=False), model)
    out["NEURAL_relight_ms"] = median_ms(lambda: held.shade(light))
    out["NEURAL_core_ms"] = median_ms(lambda: held.core_radiance(light)) if held.core is not None else 0.0
    sun = held._sun_terms(light)  # the sun core's GGX at the light's brightest directions
    out["NEURAL_sun_ms"] = median_ms(lambda: held._sun.radiance(*sun)) if sun is not None else 0.0
    plain = copy.copy(held)
    plain.sun_core = 0
    out["NEURAL_relight_no_sun_ms"] = median_ms(lambda: plain.shade(light))
    return out


def view_change_pieces(size: int = 256, n: int = 32, camera=(0.5, -6.0, 4.0)) -> dict:
    """Where view_change_bench's NEURAL re-shade goes, each piece timed alone (ms, medians of 5):
    the V rho cos rows toward a moved camera, alone and with the lobe cores worked out from them
    (their directions and exact values, as an encode reads them), the latents fitted to the rows
    off the cores, the glossy MLP, and the core terms the relight adds (the exact values less the
    decoded ones; on this plane, whose texels share their cores' sets, also their grouping a set
    at a time for the relight)."""
    from . import neural
    from .glossy import GlossyReferenceShader, GlossyTransport

    samples, tris = default_scene_samples(size)
    m = len(samples.texel_index)
    bake = BakeJob(samples, tris, np.zeros((m, 3), np.float32), n, glossy_tint=np.ones((m, 3), np.float32),
                   roughness=np.full(m, 0.4, np.float32)).run()
    model = neural.fit(GlossyTransport(GlossyReferenceShader(bake, camera)), "glossy",
                       neural.FitConfig(epochs=1, max_rows=4096))
    cams = iter([(camera[0] + 0.01 * i, camera[1], camera[2]) for i in range(100)])
    held: dict = {"src": GlossyTransport(GlossyReferenceShader(bake, camera), cache=False)}

    def rows():
        held["rows"] = GlossyReferenceShader(bake, next(cams)).rows()

    def rows_with_cores():  # as an encode reads them: the cores from the same GGX values
        GlossyReferenceShader(bake, next(cams)).rows(core=model.core)

    def project():  # the latents off the cores, as encode_source fits them
        src, k = held["src"], model.core
        projector = neural.projector_for(model.basis) if k else None
        held["z"] = np.concatenate([model.latents(held["rows"][a:a + 2048], src.core(a, a + 2048, k)[0] if k else None,
                                                  projector) for a in range(0, len(held["rows"]), 2048)])

    pieces = {name: median_ms(fn, repeat=5, warmup=1) for name, fn in
              (("ggx_rows_ms", rows), ("rows_with_cores_ms", rows_with_cores), ("projection_ms", project),
               ("mlp_ms", lambda: model.residual_features(held["z"])))}
    if model.core:  # the cores are the source's, already worked out
        shader = neural.NeuralShader(held["src"], model, held["z"])
        omega, terms = np.float32(sphere.texel_solid_angle(n)), shader.dense.take
        pieces["core_terms_ms"] = median_ms(lambda: shader._core_terms(held["src"], model.core, omega, terms),
                                            repeat=5, warmup=1)
    return pieces


def run_core(quick: bool = False) -> dict:
    images: dict = {}
    report = _run_core(quick, images)
    report["_images"] = images
    return report


def stage(name: str, fn, *args, **kwargs):
    """fn(*args, **kwargs), with a line on stderr before and after it: a full run takes many
    minutes, and shows where it is."""
    print(f"bench: {name} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    result = fn(*args, **kwargs)
    print(f"bench: {name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return result


def _run_core(quick: bool, images: dict) -> dict:
    torch = _have_torch()
    if quick:
        return {"machine": machine(), "quick": True,
                "bake": stage("bake", bake_bench, 64, 32, repeat=1),
                "relight": stage("relight", relight_bench, [64, 128], 32),
                "methods": stage("methods", lambda: methods_bench(32, 32, budgets=(16, 192), rotations=1,
                                                                  keep_images=images, neural_epochs=5)
                                 + glossy_methods_bench(32, 32, budgets=(16, 192), rotations=1, receiver="sphere",
                                                        keep_images=images, neural_epochs=5)),
                "live": stage("live rotation", live_bench, 64, ns=(32,)),
                "equal_error": stage("equal error", equal_error_bench, 32, 32, rotations=1, neural_epochs=5,
                                     budgets=(96, 192, 384), tpi_budgets=(192, 768)) if torch else [],
                "view_change": stage("camera move", view_change_bench, 64, 32) if torch else {}}
    return {"machine": machine(), "quick": False,
            "bake": stage("bake", bake_bench, 256, 32, repeat=3),
            "bake_large": stage("bake 512^2", bake_once, 512, 64, threads=2)[0],
            "relight": stage("relight", relight_bench, [128, 256], 32),
            "methods": stage("methods", lambda: methods_bench(keep_images=images)
                             + methods_bench(receiver="sphere", keep_images=images)
                             + glossy_methods_bench(keep_images=images)
                             + glossy_methods_bench(receiver="sphere", keep_images=images)
                             + glossy_methods_bench(receiver="sphere", roughness=0.2, keep_images=images)),
            # 418^2: the paper's 174k texels
            "live": stage("live rotation", lambda: live_bench() + live_bench(418, ns=(32,))),
            "equal_error": stage("equal error", equal_error_bench) if torch else [],
            "view_change": stage("camera move", view_change_bench) if torch else {}}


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
    if report.get("unchanged_rebake"):
        u = report["unchanged_rebake"]
        lines += ["", f"Bake Transport of the default scene at {u['texture_size']}² × {u['direction_res']}²: "
                      f"{u['first_s']:.2f} s; again, unchanged: {u['unchanged_s']:.3f} s (nothing re-baked)"]
    if report.get("cycles_rebake"):
        c = report["cycles_rebake"]
        top = max(int(r["method"].split()[1]) for r in c["rows"] if r["method"].startswith("Cycles"))
        lines += ["", f"## Relight against a Cycles rebake ({c['texture_size']}² texels, {c['env']}, "
                      f"{c['direction_res']}² directions; converged = Cycles {top} spp)", "",
                  "| method | seconds | rel. RMSE vs converged Cycles | rel. RMSE vs REFERENCE |",
                  "| --- | --- | --- | --- |"]
        for r in c["rows"]:
            ref = f"{100 * r['rel_rmse_vs_reference']:.2f}%" if "rel_rmse_vs_reference" in r else ""
            name = r["method"] + (" (the converged reference)" if r["method"] == f"Cycles {top} spp" else "")
            lines.append(f"| {name} | {r['seconds']:.4g} | {100 * r['rel_rmse_vs_converged']:.2f}% | {ref} |")
        if c.get("one_click"):
            u = c["one_click"]
            lines += ["", f"One-click Bake Neural Basis at the default settings ({u['texture_size']}² texels, "
                          f"{u['direction_res']}² directions, {u['epochs']} epochs; bake, train, encode, shade): "
                          f"{u['first_s']:.1f} s, {100 * u['rel_rmse_vs_converged']:.2f}% relative RMSE against the "
                          f"converged Cycles bake. Again, unchanged: {u['unchanged_s']:.2f} s (re-baked "
                          f"{len(u['steps']['bake']['baked'])}, re-trained {len(u['steps']['train']['trained'])}, "
                          f"re-encoded {len(u['steps']['encode']['encoded'])})."]
    if report.get("live"):
        lines += ["", "## Live rotation (fast rotated light + relight, warm, median of 15)", "",
                  "| texels | directions | rotate ms | PCA-192 shade ms | PCA total ms | NEURAL shade ms (Sun Core 0; "
                  "sun core decoded) | NEURAL total ms | R rotate ms | NEURAL total with R ms | texture ms | "
                  "decoded sun planes, once, s |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in report["live"]:
            nn = (f"{r['neural_shade_ms']:.1f} ({r.get('neural_no_sun_shade_ms', float('nan')):.1f}; "
                  f"{r.get('neural_decoded_sun_shade_ms', float('nan')):.1f}) | "
                  f"{r['neural_total_ms']:.1f}" if "neural_shade_ms" in r else "— | —")
            texels = f"{r['texture_size']}²" + (f" ({r['texels'] / 1e3:.0f}k)" if r['texture_size'] > 256 else "")
            with_r = (f"{r['r_rotate_ms']:.1f} | " + (f"{r['neural_r_total_ms']:.1f}" if "neural_r_total_ms" in r else "—")
                      if "r_rotate_ms" in r else "— | —")
            lines.append(f"| {texels} | {r['direction_res']}² | {r['rotate_ms']:.1f} | "
                         f"{r['pca192_shade_ms']:.1f} | {r['total_ms']:.1f} | {nn} | {with_r} | "
                         f"{r.get('texture_ms', float('nan')):.1f} | {r.get('neural_decoded_planes_s', float('nan')):.2f} |")
    if report.get("view_change"):
        v = report["view_change"]
        lines += ["", f"## Full re-shade after a camera move ({v['texture_size']}² glossy texels, {v['direction_res']}² "
                      "directions, warm, median of 5)", "",
                  "| method | ms |", "| --- | --- |"]
        for name in ("REFERENCE", "NEURAL", "PCA 192"):
            lines.append(f"| {name} | {v[f'{name}_ms']:.0f} |")
        if "NEURAL_relight_ms" in v:
            lines += ["", f"A NEURAL relight of these glossy texels once the camera is still: "
                          f"{v['NEURAL_relight_ms']:.1f} ms, of which the lobe cores {v['NEURAL_core_ms']:.1f} ms"
                          + (f" and the sun core {v['NEURAL_sun_ms']:.1f} ms ({v['NEURAL_relight_no_sun_ms']:.1f} ms "
                             "with Sun Core 0)." if "NEURAL_sun_ms" in v else ".")]
    if report.get("material_change"):
        m = report["material_change"]
        lines += ["", f"## Full re-shade after a material colour change ({m['texture_size']}² texels, "
                      f"{m['direction_res']}² directions, NEURAL, median of {len(m['runs_s'])})", "",
                  f"Bake Neural Basis after the plane's Diffuse BSDF colour changed: {1e3 * m['median_s']:.0f} ms "
                  f"(re-baked {len(m['steps']['bake']['baked'])}, new materials only "
                  f"{len(m['steps']['bake']['new_materials_only'])}, re-trained {len(m['steps']['train']['trained'])}, "
                  f"re-encoded {len(m['steps']['encode']['encoded'])}): no ray is traced, the texel terms are kept, "
                  "the new albedo multiplies the relight."]
    if report.get("equal_error"):
        lines += ["", "## NEURAL against Haar at equal error (evaluation HDRIs, mean relative RMSE)", "",
                  "| scene | NEURAL error | NEURAL relight ms | Haar floats at that error | Haar relight ms | speed-up |",
                  "| --- | --- | --- | --- | --- | --- |"]
        lines += [_equal_error_row(r, "haar", r["haar_equal_error_floats"], r["speedup_at_equal_error"])
                  for r in report["equal_error"]]
        tpi_rows = [r for r in report["equal_error"] if r.get("haar_tpi")]
        if tpi_rows:
            lines += ["", "Against Haar as a triple product (HAAR_TPI: V and the BRDF slice truncated apart):", "",
                      "| scene | NEURAL error | NEURAL relight ms | HAAR_TPI floats at that error | HAAR_TPI relight ms "
                      "| speed-up |", "| --- | --- | --- | --- | --- | --- |"]
            lines += [_equal_error_row(r, "haar_tpi", r["haar_tpi_equal_error_floats"], r["speedup_vs_haar_tpi"])
                      for r in tpi_rows]
    if report.get("methods"):
        lines += ["", "## Bases against REFERENCE (evaluation HDRIs, mean relative RMSE over rotations)"]
        for scene in dict.fromkeys(r["scene"] for r in report["methods"]):
            lines += ["", f"### {scene}", "", methods_table([r for r in report["methods"] if r["scene"] == scene])]
    return "\n".join(lines) + "\n"


def _equal_error_row(r: dict, key: str, floats, speedup) -> str:
    """A row of the equal-error table: NEURAL against the last budget of r[key] tried (floats and
    speedup None where none reached NEURAL's error)."""
    hit = r[key][-1]
    at = (f"{floats} ({100 * hit['rel_rmse']:.2f}%)" if floats is not None
          else f"none up to {hit['floats_per_texel']} ({100 * hit['rel_rmse']:.2f}%)")
    ratio = f"{speedup:.1f}×" if speedup is not None else f"more than {hit['relight_ms'] / r['neural_relight_ms']:.0f}×"
    return (f"| {r['scene']} | {100 * r['neural_rel_rmse']:.2f}% | {r['neural_relight_ms']:.2f} | {at} | "
            f"{hit['relight_ms']:.2f} | {ratio} |")


def write(report: dict, out: str) -> None:
    os.makedirs(out, exist_ok=True)
    images = report.pop("_images", {})
    if report.get("methods"):
        write_figures(report["methods"], images, out)
    io.atomic_write_json(os.path.join(out, "report.json"), report)
    with io.atomic_path(os.path.join(out, "report.md")) as tmp:
        with open(tmp, "w") as f:
            f.write(markdown(report))


def main(quick: bool = False, out: str = "out/bench") -> int:
    report = run_core(quick)
    write(report, out)
    print(markdown(report))
    return 0

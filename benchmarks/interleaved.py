"""This checkout's light rotation or glossy rows against another checkout's, interleaved in one
process, so both are timed in the same machine state (this machine's memory-bound timings move
by half between runs; see docs/benchmarks.md, *Run-to-run variation*).

    .venv/bin/python benchmarks/interleaved.py --old DIR rotation
    .venv/bin/python benchmarks/interleaved.py --old DIR rows [--scene default|sphere]
    .venv/bin/python benchmarks/interleaved.py --old DIR camera [--scene default|sphere]
    .venv/bin/python benchmarks/interleaved.py --old DIR relight
    .venv/bin/python benchmarks/interleaved.py --old DIR sun [--scene default|sphere]
    .venv/bin/python benchmarks/interleaved.py --old DIR cores

DIR is a checkout of the older commit (`git worktree add DIR COMMIT`); its nbf_addon/lightcode.py,
nbf_addon/glossy.py or nbf_addon/neural.py is loaded beside this checkout's, and the rest of the package is this
checkout's. Each comparison first checks that both give the same result, bit for bit, then
alternates them (the order flipped every round) and prints medians in ms:
- rotation: NEURAL's "rotate the encoded map" light (`LightCode.rotated`) under *city* at 32^2 and
  64^2 directions: rotations back to back; each after a NEURAL relight of 256^2 texels, which
  flushes the caches as a rotation drag does; and the path, the rotation and that relight;
- rows: the V rho cos rows and lobe cores toward a moved camera (`GlossyReferenceShader.rows`,
  256^2 glossy texels at roughness 0.4, 32^2 directions);
- camera: NEURAL's whole re-shade after a camera move, as `bench.view_change_bench` times it;
- sun: NEURAL's glossy sun core (`glossy.SunLobes.radiance`) at the 16 brightest directions of
  the first evaluation light (*sunrise* at its first seeded rotation, 32^2 directions), over the
  256^2 glossy texels of `rows`, toward the benchmark camera; then NEURAL's whole relight of those
  texels under that light (one epoch's model), with each checkout's SunLobes, medians of 40;
- cores: NEURAL's lobe cores on the plane's 256^2 glossy texels (32^2 directions, one epoch's
  model), where texels share their cores' directions: the older checkout's
  NeuralShader._group_core and core_radiance (nbf_addon/neural.py) on this checkout's terms and
  core weights, against this checkout's; the lobe cores alone and the whole relight, medians of 40;
- relight: the dense relights (`linalg.DenseRows`, the older checkout's nbf_addon/linalg.py beside
  this one's) of NEURAL and PCA-192 at 256^2 texels and 32^2 directions under *city*: the product
  alone, NEURAL's relight after the fast rotation, and the R path (R's rotation and the relight).
  The two checkouts' textures are compared to within their own precisions (the relative RMS of
  their difference is printed) instead of bit for bit. Each is run 10 times in a row before the
  other's turn: after a relight through `tall_skinny`, OpenBLAS leaves a thread spinning for about
  10 ms, which takes the core that DenseRows' helper thread would use, so alternating call by call
  would time each DenseRows relight on one core. In the live pass nothing before a relight leaves
  one spinning.
"""
import argparse
import importlib.util
import json
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402


def _old_module(old: str, name: str):
    """The older checkout's nbf_addon/<name>.py, importing the rest of this checkout's package."""
    path = os.path.join(old, "nbf_addon", f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"nbf_addon._old_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # a dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


def _alternate(fns: dict, rounds: int, repeat: int = 1) -> dict:
    times = {k: [] for k in fns}
    names = list(fns)
    for i in range(rounds):
        for k in (names if i % 2 else names[::-1]):
            for _ in range(repeat):
                t0 = time.perf_counter()
                fns[k]()
                times[k].append((time.perf_counter() - t0) * 1e3)
    return {k: round(statistics.median(v), 2) for k, v in times.items()}


def rotation(old: str) -> dict:
    from nbf_addon import bench, envmap, lightcode, neural, sphere

    before = _old_module(old, "lightcode")
    equirect = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri("city"))).radiance
    rot = sphere.euler_xyz_matrix((0.4, -0.3, 1.2))
    out = {}
    for n in (32, 64):
        _, result = bench.bake_once(256, n, threads=2)
        nn = neural.NeuralShader(result, neural.fit(result, config=neural.FitConfig(epochs=1, max_rows=4096)))
        codes = {"old": before.LightCode(equirect, n, before.RotationModel.load(lightcode.BASE_PATH)),
                 "new": lightcode.LightCode(equirect, n)}
        a, b = (codes[k].rotated(rot) for k in ("old", "new"))
        if not (np.array_equal(a.fz, b.fz) and np.array_equal(a.sun, b.sun)):
            raise SystemExit("the two checkouts rotate the light differently")

        def after_relight(code):
            nn.shade(code.rotated(rot))  # flushes the caches, as a drag's relight does
            t0 = time.perf_counter()
            code.rotated(rot)
            return (time.perf_counter() - t0) * 1e3

        cold = {k: [] for k in codes}
        for i in range(30):
            for k in (("old", "new") if i % 2 else ("new", "old")):
                cold[k].append(after_relight(codes[k]))
        out[n] = {"back_to_back_ms": _alternate({k: (lambda c=c: c.rotated(rot)) for k, c in codes.items()}, 30, 10),
                  "after_a_relight_ms": {k: round(statistics.median(v), 2) for k, v in cold.items()},
                  "rotation_and_relight_ms": _alternate({k: (lambda c=c: nn.shade(c.rotated(rot)))
                                                         for k, c in codes.items()}, 30)}
    return out


def _glossy_bake(scene: str):
    from nbf_addon import bench
    from nbf_addon.bake import BakeJob

    samples, tris = bench.default_scene_samples(256, scene)
    m = len(samples.texel_index)
    return BakeJob(samples, tris, np.zeros((m, 3), np.float32), 32, glossy_tint=np.ones((m, 3), np.float32),
                   roughness=np.full(m, 0.4, np.float32)).run()


def rows(old: str, scene: str) -> dict:
    from nbf_addon import glossy

    modules = {"old": _old_module(old, "glossy"), "new": glossy}
    bake = _glossy_bake(scene)
    got = [modules[k].GlossyReferenceShader(bake, (0.5, -6.0, 4.0)) for k in ("old", "new")]
    if not (np.array_equal(got[0].rows(core=32), got[1].rows(core=32))
            and all(np.array_equal(x, y) for x, y in zip(got[0].core(size=32), got[1].core(size=32)))):
        raise SystemExit("the two checkouts give different rows or cores")
    cams = iter([(0.5 + 0.001 * i, -6.0, 4.0) for i in range(10000)])
    return _alternate({k: (lambda m=m: m.GlossyReferenceShader(bake, next(cams)).rows(core=32))
                       for k, m in modules.items()}, 12)


def sun(old: str, scene: str) -> dict:
    from nbf_addon import bench, glossy, neural

    modules = {"old": _old_module(old, "glossy"), "new": glossy}
    bake = _glossy_bake(scene)
    lit = neural.brightest(bench.evaluation_lights(32, 1)[0][2], neural.SUN_CORE)
    lobes = {k: m.SunLobes(m.GlossyReferenceShader(bake, (0.5, -6.0, 4.0))) for k, m in modules.items()}
    if not np.array_equal(lobes["old"].radiance(*lit), lobes["new"].radiance(*lit)):
        raise SystemExit("the two checkouts give different sun cores")
    out = {f"sun {k}": v for k, v in _alternate({k: (lambda s=s: s.radiance(*lit)) for k, s in lobes.items()}, 40).items()}
    # and NEURAL's whole relight of those texels (one epoch's model), with each checkout's sun core
    import copy

    light = bench.evaluation_lights(32, 1)[0][2]
    model = neural.fit(glossy.GlossyTransport(glossy.GlossyReferenceShader(bake, (0.5, -6.0, 4.0))), "glossy",
                       neural.FitConfig(epochs=1, max_rows=4096))
    shaders = {"new": neural.NeuralShader(glossy.GlossyTransport(glossy.GlossyReferenceShader(bake, (0.5, -6.0, 4.0)),
                                                                 cache=False), model)}
    shaders["old"] = copy.copy(shaders["new"])
    shaders["old"]._sun = lobes["old"]
    shaders["new"]._sun = lobes["new"]
    if not np.array_equal(shaders["old"].shade(light), shaders["new"].shade(light)):
        raise SystemExit("the two checkouts shade differently")
    out.update({f"relight {k}": v for k, v in _alternate({k: (lambda s=s: s.shade(light))
                                                           for k, s in shaders.items()}, 40).items()})
    return out


def camera(old: str, scene: str) -> dict:
    from nbf_addon import bench, glossy, neural

    modules = {"old": _old_module(old, "glossy"), "new": glossy}
    bake = _glossy_bake(scene)
    light = bench.evaluation_lights(32, 1)[0][2]
    model = neural.fit(glossy.GlossyTransport(glossy.GlossyReferenceShader(bake, (0.5, -6.0, 4.0))), "glossy",
                       neural.FitConfig(epochs=1, max_rows=4096))

    def reshade(module, cam):
        source = module.GlossyTransport(module.GlossyReferenceShader(bake, cam), cache=False)
        return neural.NeuralShader(source, model).shade(light)

    if not np.array_equal(reshade(modules["old"], (0.6, -6.0, 4.0)), reshade(modules["new"], (0.6, -6.0, 4.0))):
        raise SystemExit("the two checkouts shade differently")
    cams = iter([(0.5 + 0.001 * i, -6.0, 4.0) for i in range(10000)])
    return _alternate({k: (lambda m=m: reshade(m, next(cams))) for k, m in modules.items()}, 8)


def cores(old: str) -> dict:
    import copy
    import types

    from nbf_addon import bench, glossy, neural

    old_neural = _old_module(old, "neural")
    bake = _glossy_bake("default")
    light = bench.evaluation_lights(32, 1)[0][2]
    model = neural.fit(glossy.GlossyTransport(glossy.GlossyReferenceShader(bake, (0.5, -6.0, 4.0))), "glossy",
                       neural.FitConfig(epochs=1, max_rows=4096))
    new = neural.NeuralShader(glossy.GlossyTransport(glossy.GlossyReferenceShader(bake, (0.51, -6.0, 4.0)),
                                                     cache=False), model)
    if new._core_groups is None:
        raise SystemExit("the plane's texels do not share their cores' directions here")
    # the same terms and core weights, grouped and summed as the older checkout does it
    before = copy.copy(new)
    seen = np.nonzero(new.source.facing)[0]
    sets, which = neural._distinct_rows(new.core[seen])
    old_neural.NeuralShader._group_core(before, new.core_weights, seen, sets, neural._set_order(sets, which))
    before.core_radiance = types.MethodType(old_neural.NeuralShader.core_radiance, before)
    if not np.array_equal(before.core_radiance(light), new.core_radiance(light)):
        raise SystemExit("the two checkouts sum the lobe cores differently")
    out = {f"cores {k}": v for k, v in _alternate({"old": lambda: before.core_radiance(light),
                                                    "new": lambda: new.core_radiance(light)}, 40).items()}
    out.update({f"relight {k}": v for k, v in _alternate({"old": lambda: before.shade(light),
                                                           "new": lambda: new.shade(light)}, 40).items()})
    return out


def relight(old: str) -> dict:
    import copy

    from nbf_addon import bases, bench, envmap, lightcode, neural, sphere

    before = _old_module(old, "linalg")

    class Before(before.DenseRows):
        def project(self, basis_t, light):  # what the shaders did before DenseRows had one
            return before.tall_skinny(basis_t, light)

    equirect = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri("city"))).radiance
    rot = sphere.euler_xyz_matrix((0.4, -0.3, 1.2))
    _, result = bench.bake_once(256, 32, threads=2)
    nn = {"new": neural.NeuralShader(result, neural.fit(result, config=neural.FitConfig(epochs=1, max_rows=4096)))}
    pca = {"new": bases.PCAShader(result, 192)}
    for shaders in (nn, pca):
        shaders["old"] = copy.copy(shaders["new"])
        shaders["old"].dense = Before(shaders["new"].dense.full())  # the same terms in float32
    fast = envmap.FastRotation(equirect, 32)
    code = lightcode.LightCode(equirect, 32)
    light, rotated = fast.light(rot), code.rotated(rot)
    out, agree = {}, {}
    for name, shaders in (("neural", nn), ("pca192", pca)):
        a, b = (shaders[k].shade(light) for k in ("old", "new"))
        agree[name] = float(np.sqrt(np.mean((a - b) ** 2) / np.mean(a ** 2)))
        vector = np.random.default_rng(0).standard_normal((shaders["new"].dense.width, 3)).astype(np.float32)
        out[f"{name}_product_ms"] = _alternate({k: (lambda s=s: s.dense.dot(vector)) for k, s in shaders.items()}, 8, 10)
    out["neural_relight_ms"] = _alternate({k: (lambda s=s: s.shade(fast.light(rot))) for k, s in nn.items()}, 8, 10)
    out["pca192_relight_ms"] = _alternate({k: (lambda s=s: s.shade(fast.light(rot))) for k, s in pca.items()}, 8, 10)
    out["neural_r_path_ms"] = _alternate({k: (lambda s=s: s.shade(code.rotated(rot))) for k, s in nn.items()}, 8, 10)
    a, b = (nn[k].shade(rotated) for k in ("old", "new"))
    agree["neural_r"] = float(np.sqrt(np.mean((a - b) ** 2) / np.mean(a ** 2)))
    out["relative_rms_difference"] = agree
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, help="a checkout of the older commit")
    ap.add_argument("what", choices=("rotation", "rows", "camera", "relight", "sun", "cores"))
    ap.add_argument("--scene", choices=("default", "sphere"), default="default")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    if a.what in ("rotation", "relight", "cores"):
        result = {"rotation": rotation, "relight": relight, "cores": cores}[a.what](a.old)
    else:
        result = {"rows": rows, "camera": camera, "sun": sun}[a.what](a.old, a.scene)
    print(json.dumps({"what": a.what, "scene": a.scene, "old": a.old, "ms": result}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""REFERENCE against this bpy's Cycles, and one Cycles version's bake against another's.

    .venv/bin/python benchmarks/cycles_versions.py [--save A.npy] [--against B.npy]

The scene of tests/test_cycles.py (the default plane and its occluders, 64^2 texels, courtyard
rotated by (0.5, -0.4, 1.1)): Cycles' DIFFUSE {DIRECT, COLOR} bake at 1024 and 4096 samples,
against NBF's REFERENCE at 64^2 directions (relative RMSE over the texels 2 or more from a UV
border, and the ratio of the means). --save writes the 4096-sample bake; --against compares it
with one another bpy wrote (run once under each bpy, e.g. 5.0.1 on Python 3.11 and 5.3.1 on 3.13),
and finds the sub-texel offset that best brings one texture onto the other (rows are v, columns u).
"""
import argparse
import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

import numpy as np  # noqa: E402

SIZE, ROTATION = 64, (0.5, -0.4, 1.1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--save", help="write the 4096-sample Cycles bake here (.npy)")
    ap.add_argument("--against", help="a 4096-sample Cycles bake another bpy saved (.npy)")
    args = ap.parse_args()
    import bpy

    import blender_scene
    import conftest
    from nbf_addon.raster import erode
    from nbf_addon.shade import relative_rmse

    conftest.extension_module()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    recv, _ = blender_scene.default_scene()
    image = blender_scene.load_env("courtyard")
    blender_scene.cycles_world(image, ROTATION)
    cycles = {s: blender_scene.cycles_diffuse_bake(recv[0], SIZE, samples=s).copy() for s in (1024, 4096)}
    scene = bpy.context.scene
    scene.nbf.env_image, scene.nbf.rotation, scene.nbf.texture_size = image, ROTATION, SIZE
    scene.nbf.cache_dir, scene.nbf.direction_res = tempfile.mkdtemp(prefix="nbf-cycles-") + os.sep, 64
    for o in scene.objects:
        o.select_set(o == recv[0])
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    px = np.empty(SIZE * SIZE * 4, np.float32)
    bpy.data.images[f"NBF_{recv[0].name}"].pixels.foreach_get(px)
    px = px.reshape(-1, 4)
    inner = erode(px[:, 3].reshape(SIZE, SIZE) > 0.5, 2).ravel()
    for samples, bake in cycles.items():
        ratio = px[inner, :3].mean(0) / bake[inner, :3].mean(0)
        print(f"bpy {bpy.app.version_string}, Cycles {samples} samples: REFERENCE {relative_rmse(px[inner, :3], bake[inner, :3]):.4f} "
              f"relative RMSE, mean ratio {' '.join(f'{r:.4f}' for r in ratio)}")
    print(f"Cycles 1024 against 4096 samples: {relative_rmse(cycles[1024][inner, :3], cycles[4096][inner, :3]):.4f}")
    if args.save:
        np.save(args.save, cycles[4096])
    if args.against:
        other = np.load(args.against)
        mine, theirs = cycles[4096][inner, :3], other[inner, :3]
        apart = np.abs(mine.mean(1) / np.maximum(theirs.mean(1), 1e-6) - 1) > 0.05
        print(f"this Cycles against {args.against}: {relative_rmse(mine, theirs):.4f} relative RMSE, "
              f"{100 * apart.mean():.1f}% of the texels more than 5% apart")
        for name, src, dst in (("the other Cycles", other, cycles[4096]), ("REFERENCE", px, other),
                               ("REFERENCE", px, cycles[4096])):
            error, dx, dy = best_shift(src[:, :3], dst[:, :3], inner)
            which = "the other Cycles" if dst is other else "this Cycles"
            print(f"{name} shifted by ({dx:+.3f}, {dy:+.3f}) texels (u, v) to match {which}: {error:.4f}")
    return 0


def best_shift(src, dst, inner, step: float = 0.125):
    """The sub-texel offset (bilinear, on a grid of `step`, up to half a texel) that brings the
    (SIZE^2, 3) texture `src` closest to `dst` over `inner`: (relative RMSE, du, dv)."""
    from nbf_addon.shade import relative_rmse

    img = src.reshape(SIZE, SIZE, 3)
    ys, xs = np.mgrid[0:SIZE, 0:SIZE].astype(float)
    best = None
    for dx in np.arange(-0.5, 0.5 + 1e-9, step):
        for dy in np.arange(-0.5, 0.5 + 1e-9, step):
            x, y = np.clip(xs + dx, 0, SIZE - 1), np.clip(ys + dy, 0, SIZE - 1)
            x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
            x1, y1 = np.minimum(x0 + 1, SIZE - 1), np.minimum(y0 + 1, SIZE - 1)
            fx, fy = (x - x0)[..., None], (y - y0)[..., None]
            moved = (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x1] * fx * (1 - fy)
                     + img[y1, x0] * (1 - fx) * fy + img[y1, x1] * fx * fy).reshape(-1, 3)
            error = relative_rmse(moved[inner], dst[inner])
            if best is None or error < best[0]:
                best = (error, float(dx), float(dy))
    return best


if __name__ == "__main__":
    sys.exit(main())

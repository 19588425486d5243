"""One step of a rotation drag in a Blender session, everything included: the live pass's fast
rotated light, the NEURAL relight, the texture and its copy into the Blender image.

    .venv/bin/python benchmarks/live_step.py [--size 256] [--n 32] [--steps 30] [--light-rotation NETWORK]

The default scene's plane is baked and fitted (2 epochs: the relight's cost does not depend on
the weights) with Bake Neural Basis, then `live.reshade` runs as the viewport's update callback
does (interactive: the fast light), and once with the exact resample, as the settled pass does.
`--light-rotation NETWORK` takes NEURAL's other light path, the light latent rotated by R.
Last, a newly picked environment's first change: its fast light built on the calling thread (as
in background mode) against a viewport session's UI thread, where a worker thread builds it.
"""
import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

import numpy as np  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--light-rotation", choices=("RESAMPLE", "NETWORK"), default="RESAMPLE")
    args = ap.parse_args()
    import conftest  # registers the repository as the extension `nbf`, as the tests do

    ext = conftest.extension_module()
    import bpy

    import blender_scene

    bpy.ops.wm.read_factory_settings(use_empty=True)
    if not hasattr(bpy.types.Scene, "nbf"):
        ext.register()
    scene = bpy.context.scene
    scene.nbf.cache_dir = tempfile.mkdtemp(prefix="nbf-live-") + os.sep
    blender_scene.default_scene()
    scene.nbf.env_image = blender_scene.load_env("city")
    scene.nbf.texture_size, scene.nbf.direction_res, scene.nbf.train_epochs = args.size, args.n, 2
    scene.nbf.method = 'NEURAL'
    scene.nbf.light_rotation = args.light_rotation
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    live = ext.operators.live

    def timed(exact, steps, offset):
        times = []
        for i in range(steps):
            scene.nbf["rotation"] = (offset, 0.0, 0.02 * (i + 1))  # no update callback: reshade is timed alone
            t = time.perf_counter()
            assert live.reshade(scene, exact=exact)
            times.append(time.perf_counter() - t)
        return 1e3 * float(np.median(times))

    fast = timed(False, args.steps, 0.1)
    exact = timed(True, max(3, args.steps // 3), 0.2)
    print(f"{args.size}^2 texels, {args.n}^2 directions, NEURAL ({args.light_rotation}): a live step (fast light, relight, texture, "
          f"image) {fast:.1f} ms median of {args.steps}; with the exact resample {exact:.0f} ms")
    first = first_change(live, scene)
    print("the first change under a newly picked environment: "
          f"{first['sync_ms']:.0f} ms building its fast light on the calling thread (background mode); in a viewport "
          f"session {first['ui_ms']:.0f} ms on the UI thread, the worker building it in {first['worker_ms']:.0f} ms")
    return 0


def first_change(live, scene, runs: int = 3) -> dict:
    """A newly picked environment's first change: the live step with its fast light (or R's light
    latent) built on the calling thread, as background mode does, against a viewport session's,
    where the UI thread reads the pixels and a worker builds it (medians of `runs`)."""
    sync, ui, worker = [], [], []
    real = live.interactive
    try:
        for i in range(runs):
            for mode, times in ((False, sync), (True, ui)):
                live._FAST.clear(), live._CODES.clear()
                live.interactive = lambda mode=mode: mode
                scene.nbf["rotation"] = (0.3, 0.1 * i, 1.0 + 0.1 * (i + mode))
                t = time.perf_counter()
                live.reshade(scene, exact=False, stale_glossy=mode)  # as a dragged setting's update runs it
                times.append(time.perf_counter() - t)
                if mode:
                    for thread in list(live._FAST_BUILDS.values()):
                        thread.join()
                    worker.append(time.perf_counter() - t)
    finally:
        live.interactive = real
        live._PENDING.clear()
    return {k: 1e3 * float(np.median(v)) for k, v in (("sync_ms", sync), ("ui_ms", ui), ("worker_ms", worker))}


if __name__ == "__main__":
    sys.exit(main())

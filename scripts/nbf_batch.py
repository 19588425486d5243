"""Headless batch bake for Blender:

    blender -b scene.blend --python scripts/nbf_batch.py -- --objects Plane Floor --env sky.exr --out DIR

Runs "Bake Neural Basis" on the named objects (every visible mesh, curve, text and instance occludes): bake, train, encode
and shade with NEURAL under the environment and rotation, skipping what did not change; or, with
--method REFERENCE/PCA/SH/HAAR/HAAR_TPI/SG, bakes and shades with that method. Writes DIR/NBF_<object>.exr
(a '/' or '\\' in a name becomes '_', with a hash of the name; summary.json's "files" maps each object)
and DIR/summary.json (with the one-click summary: what ran, what was skipped, timings).
--light-rotation network lights NEURAL through the rotation network R (lightcode).
Exit code 0 on success, 2 on bad input with a one-line message, 1 on an internal error (with its
traceback). Progress shows as "NBF: <step>: 40%" lines. Needs the NBF extension enabled.
"""
import argparse
import hashlib
import json
import math
import os
import sys
import time
import traceback

import bpy


def _digest(name: str) -> str:
    return hashlib.sha1(name.encode("utf-8")).hexdigest()[:8]


def _cut(text: str, limit: int, name: str) -> str:
    """`text` where it fits in `limit` UTF-8 bytes, else cut to fit with a hash of `name`."""
    if len(text.encode("utf-8")) <= limit:
        return text
    return text.encode("utf-8")[:limit - 9].decode("utf-8", "ignore") + "-" + _digest(name)


def output_name(name: str) -> str:
    """The file NBF_<object>.exr an object's texture is written to. Blender allows '/' (and '\\')
    in object names, which would write elsewhere, outside the output folder with '..': those become
    '_', with a hash of the exact name, so that 'a/b' and 'a_b' do not share a file. A name too
    long for a file name (255 bytes, with the '.tmp-' of its temporary) is cut, with its hash."""
    safe = name.replace("/", "_").replace("\\", "_")
    if safe != name:
        safe += "-" + _digest(name)
    return _cut(f"NBF_{safe}", 255 - len(".tmp-") - len(".exr"), name) + ".exr"


def result_image_name(name: str) -> str:
    """The image Shade writes an object's texture to: NBF_<object>, cut to Blender's name limit
    with a hash of the name (the rule of the extension's operators/common.result_image_name)."""
    return _cut(f"NBF_{name}", 255, name)


def renders(obj, scene) -> bool:
    """obj is visible in the view layer and renders, itself and through at least one of its
    collections, and is no instancer hidden from renders (the rule of the extension's
    operators/extract.renders and shows_itself)."""
    if obj.hide_render or not obj.visible_get(view_layer=bpy.context.view_layer):
        return False
    if not obj.show_instancer_for_render and (obj.is_instancer or len(obj.particle_systems)):
        return False
    rendered, todo = set(), [scene.collection]
    while todo:
        c = todo.pop()
        if c.name not in rendered:
            rendered.add(c.name)
            todo += [child for child in c.children if not child.hide_render]
    return any(c.name in rendered for c in obj.users_collection)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # a usage mistake is bad input too: one line, exit 2
        self.exit(2, f"nbf: {message} (--help lists the options)\n")


def parse(argv):
    ap = _Parser(prog="blender -b scene.blend --python nbf_batch.py --",
                                 description="NBF headless bake and shade")
    ap.add_argument("--objects", nargs="+", required=True, help="names of the mesh objects to bake")
    ap.add_argument("--env", required=True,
                    help="equirectangular .exr environment, or the name of an HDRI Blender ships (e.g. forest)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--rotation", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                    help="Euler XYZ radians (default: the scene's scene.nbf.rotation)")
    ap.add_argument("--texture-size", type=int, default=None)
    ap.add_argument("--direction-res", type=int, default=None)
    ap.add_argument("--method", default="NEURAL", choices=("NEURAL", "REFERENCE", "PCA", "SH", "HAAR", "HAAR_TPI", "SG"))
    ap.add_argument("--budget", type=int, default=None,
                    help="PCA, SH, HAAR, HAAR_TPI, SG: floats per texel (default: the scene's Budget)")
    ap.add_argument("--epochs", type=int, default=None, help="NEURAL: training epochs (default: the scene's)")
    ap.add_argument("--glossy-core", type=int, default=None,
                    help="NEURAL: directions of each glossy texel's lobe kept exactly, 0 for none "
                         "(default: the scene's Lobe Core)")
    ap.add_argument("--sun-core", type=int, default=None,
                    help="NEURAL: the environment's brightest directions integrated exactly from the baked "
                         "visibility, 0 for none (default: the scene's Sun Core)")
    ap.add_argument("--sun-visibility", choices=("bits", "decoded"), default=None,
                    help="NEURAL: the Sun Core's visibility from the baked bits or read off the decoded latent "
                         "(default: the scene's Sun Visibility)")
    ap.add_argument("--sun-shadows", choices=("traced", "cells"), default=None,
                    help="compact lights (a sun) traced at their true directions, or through the direction cells "
                         "(default: the scene's, Traced unless changed)")
    ap.add_argument("--light-rotation", choices=("resample", "network"), default=None,
                    help="NEURAL: encode the rotated environment (resample) or rotate its latent with the "
                         "rotation network R (network); default: the scene's setting")
    return ap.parse_args(argv)


def fail(message):
    print(f"nbf: {message}", file=sys.stderr)
    return 2


def run(argv) -> int:
    a = parse(argv)
    if not hasattr(bpy.types.Scene, "nbf"):
        return fail("the NBF extension is not enabled in this Blender")
    scene = bpy.context.scene
    missing = [n for n in a.objects if n not in bpy.data.objects]
    if missing:
        return fail(f"no object named {', '.join(missing)} in {bpy.data.filepath or 'this file'}")
    not_mesh = [n for n in a.objects if bpy.data.objects[n].type != 'MESH']
    if not_mesh:
        return fail(f"not a mesh: {', '.join(not_mesh)}: name mesh objects to bake")
    outside = [n for n in a.objects if n not in bpy.context.view_layer.objects]
    if outside:
        return fail(f"not in the active view layer: {', '.join(outside)}: include their collections")
    hidden = [n for n in a.objects if not renders(bpy.data.objects[n], scene)]
    if hidden:
        return fail(f"hidden or disabled for rendering: {', '.join(hidden)}: show them and enable them for rendering")
    # the settings' own bounds (their soft limits: they keep a value past them, which NBF's
    # operators refuse by name; docs/robustness.md), checked here before any work
    bounds = {name: (scene.nbf.bl_rna.properties[name].soft_min, scene.nbf.bl_rna.properties[name].soft_max)
              for name in ("texture_size", "direction_res", "train_epochs", "budget")}
    neural_only = [flag for flag, value in (("--epochs", a.epochs), ("--glossy-core", a.glossy_core),
                                            ("--sun-core", a.sun_core), ("--sun-visibility", a.sun_visibility),
                                            ("--light-rotation", a.light_rotation)) if value is not None]
    if neural_only and a.method != "NEURAL":
        return fail(f"{', '.join(neural_only)}: NEURAL's settings; use them with --method NEURAL, or leave them out")
    if a.budget is not None and not bounds["budget"][0] <= a.budget <= bounds["budget"][1]:
        return fail(f"--budget {a.budget}: use %d to %d" % bounds["budget"])
    if a.budget is not None and a.method in ("NEURAL", "REFERENCE"):  # a loop over the methods passes one to all
        print(f"warning: --budget sets the compressed baselines' floats a texel; {a.method} has none and ignores it",
              file=sys.stderr)
    if a.rotation is not None and not all(math.isfinite(x) for x in a.rotation):
        return fail(f"--rotation {' '.join(map(str, a.rotation))}: give three finite angles in radians")
    if a.texture_size is not None and not bounds["texture_size"][0] <= a.texture_size <= bounds["texture_size"][1]:
        return fail(f"--texture-size {a.texture_size}: use %d to %d" % bounds["texture_size"])
    if a.direction_res is not None and (not bounds["direction_res"][0] <= a.direction_res <= bounds["direction_res"][1]
                                        or a.direction_res % 4):
        return fail(f"--direction-res {a.direction_res}: use a multiple of 4 from %d to %d" % bounds["direction_res"])
    n = scene.nbf.direction_res if a.direction_res is None else a.direction_res
    if a.method in ("HAAR", "HAAR_TPI") and n & (n - 1):  # refused by the shade, after the bake: say it now
        return fail(f"--method {a.method}: Haar wavelets need a power-of-two direction resolution (8, 16, 32, 64, "
                    f"128 or 256), {'--direction-res' if a.direction_res is not None else 'the scene has'} {n}")
    if a.epochs is not None and not bounds["train_epochs"][0] <= a.epochs <= bounds["train_epochs"][1]:
        return fail(f"--epochs {a.epochs}: use %d to %d" % bounds["train_epochs"])
    if a.glossy_core is not None and not 0 <= a.glossy_core <= 256:
        return fail(f"--glossy-core {a.glossy_core}: use 0 to 256")
    if a.sun_core is not None and not 0 <= a.sun_core <= 256:
        return fail(f"--sun-core {a.sun_core}: use 0 to 256")
    try:  # the output folder is checked before minutes of baking, not after
        os.makedirs(a.out, exist_ok=True)
        probe = os.path.join(a.out, ".nbf-write-test")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        return fail(f"cannot write to {a.out}: {e.strerror or e}")
    env = a.env
    if not os.path.splitext(env)[1] and os.sep not in env and not os.path.exists(env):  # a bundled HDRI's name
        env = os.path.join(bpy.utils.system_resource('DATAFILES'), "studiolights", "world", f"{a.env}.exr")
        if not os.path.isfile(env):
            return fail(f"no HDRI named {a.env!r} ships with Blender, and no file {a.env}: give an .exr file")
    if not os.path.isfile(env):
        return fail(f"environment file not found: {a.env}")
    try:
        image = bpy.data.images.load(os.path.abspath(env), check_existing=True)
    except RuntimeError as e:
        return fail(f"cannot load {a.env}: {e}")
    if 0 in tuple(image.size):  # loaded lazily: a file Blender cannot decode has no pixels, found here
        if image.users == 0:
            bpy.data.images.remove(image)
        return fail(f"cannot read {a.env} as an image (truncated, or not an image): give an .exr or .hdr file")
    scene.nbf.env_image = image
    if a.rotation is not None:
        scene.nbf.rotation = a.rotation
    if a.texture_size is not None:
        scene.nbf.texture_size = a.texture_size
    if a.direction_res is not None:
        scene.nbf.direction_res = a.direction_res
    if a.epochs is not None:
        scene.nbf.train_epochs = a.epochs
    if a.glossy_core is not None:
        scene.nbf.glossy_core = a.glossy_core
    if a.sun_core is not None:
        scene.nbf.sun_core = a.sun_core
    if a.sun_visibility is not None:
        scene.nbf.sun_visibility = a.sun_visibility.upper()
    if a.sun_shadows is not None:
        scene.nbf.sun_shadows = a.sun_shadows.upper()
    if a.light_rotation is not None:
        scene.nbf.light_rotation = a.light_rotation.upper()
    if a.budget is not None:
        scene.nbf.budget = a.budget
    for o in scene.objects:
        o.select_set(o.name in a.objects)
    bpy.context.view_layer.objects.active = bpy.data.objects[a.objects[0]]
    timings = {}
    steps = ((("bake_neural_basis", bpy.ops.nbf.bake_neural_basis),) if a.method == "NEURAL" else
             (("bake", bpy.ops.nbf.bake_transport), ("shade", bpy.ops.nbf.shade)))
    if a.method != "NEURAL":
        scene.nbf.method = a.method
    for step, op in steps:
        t0 = time.perf_counter()
        try:
            op()
        except RuntimeError as e:  # the operator's ERROR report
            return fail(str(e).strip().removeprefix("Error: ").strip())
        timings[step] = round(time.perf_counter() - t0, 3)
    images = {name: bpy.data.images.get(result_image_name(name)) for name in a.objects}
    unshaded = [name for name, image in images.items() if image is None]
    if unshaded:  # before any file is written: the folder keeps the earlier run's files, all of them
        return fail(f"'{unshaded[0]}' was not shaded: {scene.nbf.last_report or 'see the warnings above'}")
    written = []  # (temporary, final): every file is written beside its target first, then all renamed
    try:
        os.makedirs(a.out, exist_ok=True)
        for name, image in images.items():
            final = os.path.join(os.path.abspath(a.out), output_name(name))
            tmp = os.path.join(os.path.dirname(final), ".tmp-" + output_name(name))
            written.append((tmp, final))
            copy = image.copy()
            try:
                copy.filepath_raw = tmp
                copy.file_format = 'OPEN_EXR'
                copy.save()
            finally:
                bpy.data.images.remove(copy)
        for tmp, final in written:
            os.replace(tmp, final)
        summary = os.path.join(a.out, "summary.json")
        record = {"objects": a.objects, "files": {name: output_name(name) for name in a.objects}, "env": a.env,
                  "rotation": list(scene.nbf.rotation),
                  "method": scene.nbf.method, "light_rotation": scene.nbf.light_rotation,
                  "sun_core": int(scene.nbf.sun_core), "sun_visibility": scene.nbf.sun_visibility,
                  "sun_shadows": scene.nbf.sun_shadows,
                  "timings_s": timings,
                  "report": scene.nbf.last_report}
        one_click = scene.nbf.last_report.rsplit("summary: ", 1)[-1]  # Bake Neural Basis names its summary
        if a.method == "NEURAL" and os.path.isfile(one_click):
            with open(one_click) as f:
                record["bake_neural_basis"] = json.load(f)
        with open(summary + ".tmp", "w") as f:
            json.dump(record, f, indent=2)
        os.replace(summary + ".tmp", summary)
    except (OSError, RuntimeError) as e:
        return fail(f"cannot write to {a.out}: {e}")
    finally:  # a failed save leaves no temporary file behind
        for tmp, _ in written:
            if os.path.exists(tmp):
                os.remove(tmp)
    print(f"nbf: {len(a.objects)} object(s) -> {a.out}")
    return 0


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    try:
        code = run(argv)
    except Exception as e:  # noqa: BLE001 - not bad input: a defect; its traceback, and exit 1, not Blender's 0
        traceback.print_exc()
        print(f"nbf: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        code = 1
    if bpy.app.background:
        sys.exit(code)

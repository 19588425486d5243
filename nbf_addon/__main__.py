"""Command line: python -m nbf_addon {bake,train,encode,shade,demo,bench,pretrain,pretrain-rotation,pretrain-transport} --help.

Exit codes: 0 success, 2 bad input (one line on stderr), 130 cancelled with Ctrl-C.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from . import envmap, io, limits, scenes, sphere
from .bake import BakeJob, BakeResult, content_hash
from .errors import Cancelled, InputError
from .shade import ReferenceShader, relative_rmse, to_texture


def _progress(desc: str, total: int = 1000):
    try:
        from tqdm import tqdm
    except ImportError:  # plain text fallback
        state = {"last": -1}

        def update(f):
            pct = int(f * 100)
            if pct // 10 != state["last"] // 10:
                print(f"{desc}: {pct}%", file=sys.stderr)
                state["last"] = pct

        return update, lambda: None
    bar = tqdm(total=total, desc=desc, unit="‰", leave=False, file=sys.stderr)

    def update(f):
        bar.n = int(f * total)
        bar.refresh()

    return update, bar.close


def _reporter(json_lines: bool, desc: str, quiet: bool = False):
    """(report(progress dict), close()): JSON lines on stdout, a progress bar on stderr, or nothing."""
    if json_lines:
        return (lambda d: print(json.dumps(d), flush=True)), (lambda: None)
    if quiet:
        return None, (lambda: None)
    update, close = _progress(desc)
    return (lambda d: update(d["fraction"])), close


def _torch_missing(e: ImportError) -> InputError:
    return InputError(f"training needs torch and safetensors ({e.name} is missing): in Blender, Install Missing "
                      "Modules in the NBF preferences; from a shell, make setup")


def _load_env(spec: str) -> np.ndarray:
    ext = os.path.splitext(spec)[1].lower()
    if ext and ext != ".exr":
        raise InputError(f"{spec}: only OpenEXR environments (.exr) are read here; convert it, or name a bundled "
                         f"HDRI ({', '.join(envmap.TRAINING_HDRIS + envmap.EVALUATION_HDRIS)})")
    if not ext and (os.sep in spec or (os.altsep or os.sep) in spec or os.path.exists(spec)):
        raise InputError(f"{spec}: not an OpenEXR file (.exr); name an .exr file or a bundled HDRI "
                         f"({', '.join(envmap.TRAINING_HDRIS + envmap.EVALUATION_HDRIS)})")
    path = spec if ext == ".exr" else envmap.bundled_hdri(spec)
    clean = envmap.sanitize(envmap.read_exr(path))
    if clean.nonfinite:
        print(f"warning: {clean.nonfinite} NaN/Inf texels in {os.path.basename(path)} treated as black",
              file=sys.stderr)
    return clean.radiance


def bake_default_scene(texture_size: int, direction_res: int, threads: int | None = None,
                       backend: str = "auto", quiet: bool = False) -> list[BakeResult]:
    receivers, occluders = scenes.default_scene()
    tris = scenes.all_triangles(receivers + occluders)
    results = []
    for mesh in receivers:
        samples = mesh.rasterize(texture_size)
        albedo = np.tile(np.asarray(mesh.albedo, np.float32), (len(samples.texel_index), 1))
        key = content_hash(tris, albedo, texture_size=texture_size, direction_res=direction_res)
        job = BakeJob(samples, tris, albedo, direction_res, object_name=mesh.name, backend=backend,
                      threads=threads, content_hash=key, receiver=(mesh.uv, mesh.triangle_positions))
        update, close = _progress(f"bake {mesh.name}") if not quiet else (None, lambda: None)
        try:
            results.append(job.run(progress=update))
        finally:
            close()
    return results


def _output_folder(path: str) -> str:
    """Create the output folder before any work, so a bad one fails at once with one line."""
    try:
        os.makedirs(path, exist_ok=True)
        # a file made and removed says why a folder cannot be written to: os.access said
        # `permission denied` for a read-only file system too (docs/robustness.md)
        import tempfile

        fd, probe = tempfile.mkstemp(prefix=io.temporary_prefix(), dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(f"cannot write to {path}: {io.os_reason(e)}") from e
    return path


def _output_file(path: str, ext: str | None = None) -> str:
    """Check a file output before any work: its folder writable (`_output_folder`), not a folder
    itself, and with extension `ext` where one is given."""
    if path.endswith(("/", os.sep)) or os.path.isdir(path):
        raise InputError(f"{path} is a folder: give a file name ({ext or 'e.g. model.safetensors'})")
    if ext is not None and os.path.splitext(path)[1].lower() != ext:
        raise InputError(f"{path}: this writes {ext} files; name it ....{ext.lstrip('.')}")
    _output_folder(os.path.dirname(os.path.abspath(path)))
    return path


def _check_sizes(a) -> None:
    """The bake settings' bounds (limits: those of the scene settings)."""
    limits.check("--texture-size", a.texture_size, limits.TEXTURE_SIZE)
    limits.check("--direction-res", a.direction_res, limits.DIRECTION_RES, multiple=4)
    if a.threads is not None and a.threads < 1:
        raise InputError(f"--threads {a.threads}: use 1 or more (leave it out for every core)")


def cmd_bake(a) -> int:
    if a.scene != "default":
        raise InputError(f"unknown scene {a.scene!r}: the command line bakes the embedded 'default' scene; "
                         "bake your own scenes in Blender (nbf.bake_transport)")
    _check_sizes(a)
    _output_folder(a.out)
    for result in bake_default_scene(a.texture_size, a.direction_res, a.threads):
        path = os.path.join(a.out, f"{result.object_name}.nbfbake.npz")
        result.save(path)
        st = result.stats
        print(f"{path}: {st['covered_texels']} texels x {result.direction_res ** 2} directions, "
              f"{st['rays'] / 1e6:.1f} M rays in {st['seconds']:.2f} s ({st['backend']}, {st['threads']} threads)")
    return 0


def shade_bake(bake: BakeResult, equirect: np.ndarray, rotation, method: str = "REFERENCE",
               budget: int = 192, model=None, latents=None, light_rotation: str = "RESAMPLE",
               sun_core: int | None = None, sun_visibility: str = "BITS", sun_shadows: str = "TRACED",
               notes: list | None = None) -> np.ndarray:
    """The bake's radiance under the environment: where Sun Shadows is TRACED (and the bake holds
    its occluders) the environment's compact lights are traced at their true directions and the
    rest goes through `method`, as Shade does in Blender; `notes` gathers what was traced."""
    from . import bases, neural
    from . import sun as sun_light

    matrix = sphere.euler_xyz_matrix(rotation)
    compact = None
    if sun_shadows == "TRACED":
        rest, compact = sun_light.split(equirect, bake.direction_res)
        if len(compact) and not bake.can_trace_sun:
            raise InputError(f"{bake.object_name}'s bake holds no occluders to trace the sun against: bake again, "
                             "or shade with --sun-shadows cells")
        if len(compact):
            equirect = rest
            sun_core = 0  # the sun has left the map: NEURAL's sun core has nothing to integrate
            if notes is not None:
                notes += [compact.summary] + compact.notes
    if light_rotation == "NETWORK":
        if method != "NEURAL":
            raise InputError("--light-rotation network rotates NEURAL's light latent: use it with --method NEURAL")
        from . import lightcode

        light = lightcode.LightCode(equirect, bake.direction_res).light(matrix)
    else:
        light = envmap.equirect_to_octahedral(equirect, bake.direction_res, matrix)
    if method == "NEURAL":
        if model is None:
            raise InputError("--method NEURAL needs --model (a model from `python -m nbf_addon train`)")
        shader = neural.NeuralShader(bake, model, latents, **({} if sun_core is None else {"sun_core": sun_core}),
                                     sun_visibility=sun_visibility)
    else:
        shader = ReferenceShader(bake) if method == "REFERENCE" else bases.make_shader(method, bake, budget)
    radiance = shader.shade(light)
    if compact is not None and len(compact):
        tracer = sun_light.SunTrace(bake)
        radiance = radiance + bake.albedo * tracer.diffuse(tracer.trace(compact, matrix))
    # a non-finite texel is refused before any file is written (docs/robustness.md)
    return bases.check_finite(radiance, bake.object_name or "the bake")


def output_paths(folder: str, stem: str) -> list[str]:
    """The shaded texture's two files, checked before any work: a folder in the way of one fails
    now, not after the shade (or the whole demo)."""
    paths = [os.path.join(folder, f"{stem}{ext}") for ext in (".exr", ".png")]
    for path in paths:
        if os.path.isdir(path):
            raise InputError(f"{path} is a folder: move it, or write elsewhere with --out")
    return paths


def write_outputs(folder: str, stem: str, bake: BakeResult, radiance: np.ndarray) -> None:
    """The .exr and the .png together: each is written to a temporary file first, and both take
    their place only once both are written, so a failure leaves the earlier pair as it was."""
    exr, png = output_paths(folder, stem)
    tex = to_texture(bake, radiance)[::-1]  # files store row 0 at the top
    with io.atomic_path(exr) as exr_tmp, io.atomic_path(png) as png_tmp:
        io.write_exr(exr_tmp, tex, atomic=False)  # the temporary files are these: errors name the files
        io.write_png(png_tmp, io.tonemap_srgb8(tex[..., :3]), atomic=False)


def _check_shade_options(a) -> None:
    """Refuse the options `a.method` would ignore, and values out of range: before any work."""
    a.rotation = limits.finite3("--rotation", a.rotation)
    if (a.light_rotation or "").upper() == "NETWORK" and a.method != "NEURAL":
        raise InputError("--light-rotation network rotates NEURAL's light latent: use it with --method NEURAL")
    if a.method != "NEURAL":
        given = [flag for flag, value in (("--model", a.model), ("--latents", a.latents), ("--sun-core", a.sun_core),
                                          ("--sun-visibility", a.sun_visibility)) if value is not None]
        if given:
            raise InputError(f"{', '.join(given)} set{'s' if len(given) == 1 else ''} NEURAL's shading: "
                             f"use {'it' if len(given) == 1 else 'them'} with --method NEURAL, or leave "
                             f"{'it' if len(given) == 1 else 'them'} out")
    if a.budget is not None:
        limits.check("--budget", a.budget, limits.BUDGET)
        if a.method in ("NEURAL", "REFERENCE"):  # a warning: a loop over the methods passes one budget to all
            print(f"warning: --budget sets the compressed baselines' floats a texel; {a.method} has none and "
                  "ignores it", file=sys.stderr)
    if a.sun_core is not None:
        limits.check("--sun-core", a.sun_core, limits.CORE)


def cmd_shade(a) -> int:
    from . import neural

    _check_shade_options(a)
    _output_folder(a.out)
    bake = BakeResult.load(a.bake)
    n = bake.direction_res
    if a.method in ("HAAR", "HAAR_TPI") and n & (n - 1):  # refused before the environment is read
        raise InputError(f"--method {a.method}: Haar wavelets need a power-of-two direction_res (8, 16, 32, 64, 128 "
                         f"or 256), the bake has {n}: bake again or pick another method")
    # in --out, whatever the object's name holds, and within a file name's 255 bytes
    stem = f"{io.name_stem(bake.object_name, 255 - len('_shaded.exr'))}_shaded"
    output_paths(a.out, stem)
    equirect = _load_env(a.env)
    if bake.has_glossy:
        print(f"warning: {int(np.any(bake.glossy_tint > 0, axis=1).sum())} glossy texels are not shaded here (they "
              "need a camera) and come out with their diffuse part only; shade them in Blender", file=sys.stderr)
    model = neural.SceneModel.load(a.model) if a.model else None
    if model is not None and model.kind != "diffuse":
        raise InputError(f"{os.path.basename(a.model)} is a {model.kind} model: shade takes a diffuse one")
    if model is not None:
        _check_trained_on(bake, model, a.model)
    latents = neural.read_latents(a.latents, bake, model) if a.latents and model is not None else None
    t0 = time.perf_counter()
    notes = []
    radiance = shade_bake(bake, equirect, a.rotation, a.method, 192 if a.budget is None else a.budget, model,
                          latents, a.light_rotation.upper(), a.sun_core, (a.sun_visibility or "bits").upper(),
                          a.sun_shadows.upper(), notes)
    ms = (time.perf_counter() - t0) * 1e3
    for note in notes:
        print(note)
    write_outputs(a.out, stem, bake, radiance)
    print(f"{os.path.join(a.out, stem)}.exr/.png: {a.method}, {bake.n_texels} texels in {ms:.0f} ms "
          "(including the environment resample and the method's set-up)")
    return 0


def cmd_demo(a) -> int:
    """bake -> train -> encode -> shade (NEURAL) on the embedded scene, the one-click path."""
    from . import neural

    _check_sizes(a)
    limits.check("--epochs", a.epochs, limits.EPOCHS)
    a.rotation = limits.finite3("--rotation", a.rotation)
    equirect = _load_env(a.env)  # bad input fails before any work
    _output_folder(a.out)
    output_paths(a.out, "shaded")
    t0 = time.perf_counter()
    bake = bake_default_scene(a.texture_size, a.direction_res, a.threads)[0]
    bake.save(os.path.join(a.out, f"{bake.object_name}.nbfbake.npz"))
    t_bake = time.perf_counter() - t0
    t1 = time.perf_counter()
    config = neural.FitConfig(epochs=a.epochs)
    model_path = os.path.join(a.out, "model.safetensors")
    reused = _reusable(model_path, neural.source_key(bake, "diffuse", None, config)) is not None  # _fit's test
    model = _fit(bake, "diffuse", None, config, model_path, quiet=False)
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    latents = neural.encode_source(bake, model)
    latent_path = os.path.join(a.out, f"{bake.object_name}.latents.exr")
    neural.write_latents(latent_path, bake, latents, model)
    t_encode = time.perf_counter() - t2
    t3 = time.perf_counter()
    radiance = shade_bake(bake, equirect, a.rotation, "NEURAL", model=model,
                          latents=neural.read_latents(latent_path, bake, model))
    t_shade = time.perf_counter() - t3
    write_outputs(a.out, "shaded", bake, radiance)
    reference = shade_bake(bake, equirect, a.rotation)
    pca_radiance = shade_bake(bake, equirect, a.rotation, "PCA", 192)
    # discretisation error of the directions: against the same scene at twice the direction_res
    fine = bake_default_scene(a.texture_size, 2 * a.direction_res, a.threads, quiet=True)[0]
    summary = {
        "scene": "default", "env": a.env, "rotation": list(a.rotation), "method": "NEURAL",
        "texture_size": a.texture_size, "direction_res": a.direction_res,
        "steps": ["bake", "train", "encode", "shade"],
        "timings_s": {"bake": round(t_bake, 3), "train": round(t_train, 2), "encode": round(t_encode, 3),
                      "shade": round(t_shade, 4)},
        "bake": {k: v for k, v in bake.stats.items()},
        "skipped": {"uncovered_texels": int(bake.stats.get("uncovered_texels", 0)),
                    "glossy": "no glossy texels: DPI only, no BRDF slices, no TPI",
                    **({"train": "model.safetensors is of this bake and these fit settings: reused"} if reused else {})},
        "model": {"hash": model.hash, **{k: v for k, v in model.info.items() if k != "config"}},
        "errors": {"rel_rmse_neural_vs_reference": relative_rmse(radiance, reference),
                   "rel_rmse_pca192_vs_reference": relative_rmse(pca_radiance, reference),
                   f"rel_rmse_reference_vs_direction_res_{2 * a.direction_res}":
                       relative_rmse(reference, shade_bake(fine, equirect, a.rotation))},
    }
    io.atomic_write_json(os.path.join(a.out, "summary.json"), summary)
    print(json.dumps(summary["timings_s"]), json.dumps(summary["errors"]), "->", a.out)
    return 0


def cmd_bench(a) -> int:
    from . import bench

    _output_folder(a.out)  # before the minutes of benchmarks, not after
    return bench.main(quick=a.quick, out=a.out)


def _reusable(out: str, key: str):
    """The model at `out` where it was fitted to `key` and reads whole, else None. A model damaged
    inside, its header intact, is fitted again: it fails to load with `train again`, and training
    must then repair it, not stop at the same error (docs/robustness.md)."""
    from . import neural

    if not os.path.isfile(out) or neural.stored_source_key(out) != key:
        return None
    try:
        return neural.SceneModel.load(out)
    except InputError:
        return None


def _fit(bake, kind, camera, config, out, checkpoint=None, json_lines=False, cancel_file=None, quiet=True):
    """Fit (or reuse) the scene model of `bake` and save it to `out` atomically."""
    try:
        from . import neural
        import torch  # noqa: F401
    except ImportError as e:
        raise _torch_missing(e) from e
    key = neural.source_key(bake, kind, camera, config)
    for folder in {os.path.dirname(os.path.abspath(p)) for p in (out, checkpoint or out)}:
        io.remove_stale_temporaries(folder)  # those a killed worker left mid-write (docs/robustness.md)
    model = _reusable(out, key)
    if model is not None:
        if json_lines:
            print(json.dumps({"skipped": True, "reason": "unchanged", "out": out}), flush=True)
        return model
    source = neural.fit_source(bake, kind, camera)
    if source.n_texels == 0:
        raise InputError(f"'{bake.object_name}' has no {kind} texels: nothing to train")
    report, close = _reporter(json_lines, f"train {kind}", quiet)
    cancelled = (lambda: os.path.exists(cancel_file)) if cancel_file else None
    checkpoint = checkpoint or out + ".checkpoint"
    try:
        model = neural.fit(source, kind, config, checkpoint, progress=report, cancelled=cancelled, source_hash=key)
    except neural.TrainingDiverged as e:
        raise InputError(str(e)) from e
    finally:
        close()
    model.info["camera"] = None if camera is None else [float(c) for c in camera]
    note = neural.checkpoint_note(model.info, bake.object_name or "the bake", kind)
    if note:
        print(f"warning: {note}", file=sys.stderr, flush=True)
    model.save(out)
    if os.path.exists(checkpoint):
        os.unlink(checkpoint)  # the model holds everything now
    return model


def _same_path(a: str, b: str) -> bool:
    """One file under two names (the same path, a symbolic or a hard link)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist
        return False


def _checkpoint_file(path: str, a, explicit: bool = True) -> str:
    """Check train's checkpoint before any work: the fit writes it and deletes it once the model is
    saved, so it must be no other file of the run (the bake, the model, the cancel file) and, where
    `--checkpoint` names an existing file, a training checkpoint (neural.is_fit_checkpoint), not a
    file of the user's. The default, MODEL.checkpoint, is the run's own name: a file there that is
    no checkpoint (a truncated one) is started afresh and replaced, as before."""
    from . import neural

    if path.endswith(("/", os.sep)) or os.path.isdir(path):
        raise InputError(f"--checkpoint {path} is a folder: give a file name")
    _output_file(path)
    same = [name for name, other in (("the bake", a.bake), ("--out", a.out), ("--cancel-file", a.cancel_file))
            if other and _same_path(other, path)]
    if same:
        raise InputError(f"--checkpoint {path} is {same[0]}: training writes and then deletes its checkpoint; "
                         "name another file")
    if explicit and os.path.exists(path) and not neural.is_fit_checkpoint(path):
        raise InputError(f"--checkpoint {path} exists and is not a training checkpoint: training would overwrite "
                         "and then delete it; name another file")
    return path


def cmd_train(a) -> int:
    """Fit the scene model to a bake (the per-scene fine-tune); the training worker of nbf.train."""
    from . import neural

    limits.check("--glossy-core", a.glossy_core, limits.CORE)
    limits.check("--epochs", a.epochs, limits.EPOCHS)
    if a.camera is not None and a.kind != "glossy":
        raise InputError("--camera sets the view of glossy texels: use it with --kind glossy")
    if a.camera is not None:
        a.camera = limits.finite3("--camera", a.camera, "coordinates")
    _output_file(a.out, ".safetensors")
    a.checkpoint = _checkpoint_file(a.checkpoint or a.out + ".checkpoint", a, explicit=a.checkpoint is not None)
    bake = BakeResult.load(a.bake)
    config = neural.FitConfig(epochs=a.epochs, seed=a.seed, glossy_core=a.glossy_core, base=not a.no_base)
    if a.config:  # the whole fit configuration, as nbf.train passes it
        try:
            fields = json.loads(a.config)
        except ValueError as e:
            raise InputError(f"--config is not JSON: {e}") from e
        config = neural.FitConfig.from_fields(fields)
    t0 = time.perf_counter()
    model = _fit(bake, a.kind, a.camera, config, a.out, a.checkpoint, a.json, a.cancel_file, quiet=False)
    print(json.dumps({"done": True, "out": a.out, "model_hash": model.hash, "seconds": round(time.perf_counter() - t0, 2),
                      **{k: v for k, v in model.info.items() if k != "config"}}), flush=True)
    return 0


def _check_trained_on(bake, model, path: str) -> None:
    """InputError unless the diffuse `model` was fitted to this bake (its transport and settings)."""
    from . import neural

    cfg = dict(model.info.get("config", {}))
    cfg["betas"] = tuple(cfg.get("betas", (0.5, 0.999)))
    if model.source_hash != neural.source_key(bake, "diffuse", None, neural.FitConfig(**cfg)):
        raise InputError(f"{os.path.basename(path)} was trained on another bake: train it again on this one")


def cmd_encode(a) -> int:
    """Write the latent texture of a bake under a scene model."""
    from . import neural

    _output_file(a.out, ".exr")
    bake = BakeResult.load(a.bake)
    model = neural.SceneModel.load(a.model)
    if model.kind != "diffuse":
        raise InputError(f"{os.path.basename(a.model)} is a {model.kind} model: the command line encodes diffuse "
                         "models; glossy latents are written by nbf.encode in Blender")
    _check_trained_on(bake, model, a.model)
    t0 = time.perf_counter()
    latents = neural.encode_source(bake, model)
    neural.write_latents(a.out, bake, latents, model)
    print(f"{a.out}: {bake.n_texels} texels x {neural.LATENT_SIZE} floats in {time.perf_counter() - t0:.2f} s "
          f"(model {model.hash})")
    return 0


def cmd_pretrain(a) -> int:
    """Pretrain the paper-form networks on procedural data (training-list HDRIs only); resumes from --out."""
    import numpy as np

    try:
        from . import datasets, train
    except ImportError as e:
        raise _torch_missing(e) from e
    if a.n not in (16, 32, 64, 128):
        raise InputError(f"--n {a.n}: maps must be 16, 32, 64 or 128 texels a side")
    small = [f"--{name} {getattr(a, name)}" for name in ("steps", "batch", "lights", "maps") if getattr(a, name) < 1]
    if small:
        raise InputError(f"{', '.join(small)}: use 1 or more")
    _output_file(a.out, ".safetensors")
    rng = np.random.default_rng(a.seed)
    vis = datasets.random_visibility(a.n, a.maps, rng)
    pools = train.Pools(light=datasets.random_lights(a.n, a.lights, rng), visibility=vis,
                        transport=datasets.transport(vis, datasets.random_unit(rng, a.maps, upper=True)),
                        brdf=datasets.random_ggx(a.n, a.maps, rng))
    config = train.TrainConfig(n=a.n, mode=a.mode, steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed)
    report, close = _reporter(a.json, f"pretrain {a.mode}")
    try:
        model, state = train.train(pools, config, a.out, progress=report)
    except train.TrainingDiverged as e:
        raise InputError(str(e)) from e
    finally:
        close()
    error = train.evaluate(model, pools, a.mode) if a.mode != "rotation" else None
    print(json.dumps({"done": True, "out": a.out, "step": state.step, "seconds": round(state.seconds, 1),
                      "train_relative_error": error}))
    return 0


def cmd_pretrain_rotation(a) -> int:
    """Train R (lightcode) on the training HDRIs' skies and write it to --out."""
    try:
        from . import train_rotation
    except ImportError as e:
        raise _torch_missing(e) from e
    if a.steps < 1 or a.skies_per_rotation < 1:
        raise InputError(f"--steps {a.steps}, --skies-per-rotation {a.skies_per_rotation}: train at least one "
                         "step on at least one sky")
    _output_file(a.out, ".safetensors")
    report, close = _reporter(a.json, "pretrain rotation")
    try:
        names = [x for x in envmap.TRAINING_HDRIS if x != a.validate_on]
        validation = train_rotation.Skies(names=[a.validate_on]) if a.validate_on != "none" else None
        model = train_rotation.fit(steps=a.steps, seed=a.seed, lr=a.lr, progress=report,
                                   train_mixing=not a.kernel_only, per_rotation=a.skies_per_rotation,
                                   skies=train_rotation.Skies(names=names), validation=validation)
    except FloatingPointError as e:
        raise InputError(str(e)) from e
    finally:
        close()
    model.save(a.out)
    print(json.dumps({"done": True, "out": a.out, "steps": a.steps, "seconds": model.info["seconds"],
                      "held_out_start": model.info["held_out_start"], "held_out_end": model.info["held_out_end"],
                      "kept_step": model.info["kept_step"], "held_out_kept": model.info["held_out_kept"]}))
    return 0


def cmd_pretrain_transport(a) -> int:
    """Train the transport base of NEURAL's decoder on procedural receivers (transport_base.py)."""
    try:
        from . import neural, transport_base
        import torch  # noqa: F401
    except ImportError as e:
        raise _torch_missing(e) from e
    if a.rows < 256:
        raise InputError(f"--rows {a.rows}: train on at least 256 rows")
    limits.check("--epochs", a.epochs, limits.EPOCHS)
    config = neural.FitConfig(epochs=a.epochs, max_rows=a.rows, seed=a.seed, base=False)
    a.out = _output_file(a.out or os.path.join("out", "train", f"transport_base_{a.kind}.safetensors"),
                         ".safetensors")
    report, close = _reporter(a.json, f"pretrain transport ({a.kind})")
    checkpoint = a.out + ".checkpoint"
    t0 = time.perf_counter()
    try:
        model = transport_base.pretrain(a.kind, config, a.rows, a.seed, checkpoint, progress=report)
    except neural.TrainingDiverged as e:
        raise InputError(str(e)) from e
    finally:
        close()
    try:
        model.save(a.out, half=True)  # float16 but for the basis and zscale: the two bases take 10 MB, not 14
        half = True
    except InputError:  # a short run's small weights would be lost in float16
        model.save(a.out)
        half = False
    if os.path.exists(checkpoint):
        os.unlink(checkpoint)
    print(json.dumps({"done": True, "out": a.out, "kind": a.kind, "float16": half,
                      "model_hash": model.rounded_to_half().hash if half else model.hash,
                      "trained_hash": model.hash,
                      "seconds": round(time.perf_counter() - t0, 1), "fit_seconds": model.info["fit_seconds"],
                      "pca_relative_residual": model.info["pca_relative_residual"],
                      "relative_residual": model.info["relative_residual"]}), flush=True)
    return 0


def neural_epochs() -> int:
    from .neural import FitConfig

    return FitConfig.epochs


def neural_glossy_core() -> int:
    from .neural import FitConfig

    return FitConfig.glossy_core


def neural_sun_core() -> int:
    from .neural import SUN_CORE

    return SUN_CORE


def parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="python -m nbf_addon", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, out):
        sp.add_argument("--texture-size", type=int, default=128, help="texels per side (default 128)")
        sp.add_argument("--direction-res", type=int, default=32, help="octahedral side per texel (default 32)")
        sp.add_argument("--threads", type=int, default=None, help="ray-tracing threads (default: all cores)")
        sp.add_argument("--out", default=out, help=f"output folder (default {out})")

    b = sub.add_parser("bake", help="bake visibility and transport of the embedded scene")
    b.add_argument("--scene", default="default", help="'default', the embedded scene")
    common(b, "out/bake")
    b.set_defaults(run=cmd_bake)

    s = sub.add_parser("shade", help="shade a bake file's diffuse texels under an environment with a method")
    s.add_argument("bake", help="a .nbfbake.npz file")
    s.add_argument("--env", default="courtyard", help="an .exr file or a bundled HDRI name (default courtyard)")
    s.add_argument("--rotation", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                   help="Euler XYZ in radians")
    s.add_argument("--method", choices=("REFERENCE", "NEURAL", "PCA", "SH", "HAAR", "HAAR_TPI", "SG"), default="REFERENCE")
    s.add_argument("--budget", type=int, default=None,
                   help="floats per texel for PCA, SH, HAAR, HAAR_TPI and SG (default 192)")
    s.add_argument("--model", help="NEURAL: the scene model (from train)")
    s.add_argument("--latents", help="NEURAL: the latent texture (from encode); encoded on the fly when omitted")
    s.add_argument("--light-rotation", choices=("resample", "network"), default="resample",
                   help="NEURAL: encode the rotated environment (resample, exact) or rotate its latent with "
                        "the rotation network R (network)")
    s.add_argument("--sun-core", type=int, default=None,
                   help="NEURAL: the environment's brightest directions integrated exactly from the visibility "
                        f"(default {neural_sun_core()}; 0: none)")
    s.add_argument("--sun-visibility", choices=("bits", "decoded"), default=None,
                   help="NEURAL: the sun core's visibility from the bake's bits (bits, exact) or read off the "
                        "decoded latent (decoded: nothing stored beyond the latent)")
    s.add_argument("--sun-shadows", choices=("traced", "cells"), default="traced",
                   help="lights too compact for the direction cells (a sun) traced at their true directions "
                        "(traced, the default) or sent through the cells with the rest (cells)")
    s.add_argument("--out", default="out/shade", help="output folder")
    s.set_defaults(run=cmd_shade)

    d = sub.add_parser("demo", help="bake, train, encode and shade (NEURAL) the embedded scene into out/demo")
    d.add_argument("--env", default="courtyard", help="an .exr file or a bundled HDRI name (default courtyard)")
    d.add_argument("--epochs", type=int, default=neural_epochs(), help="training epochs")
    d.add_argument("--rotation", type=float, nargs=3, default=(0.4, -0.3, 1.2), metavar=("X", "Y", "Z"))
    common(d, "out/demo")
    d.set_defaults(run=cmd_demo)

    e = sub.add_parser("bench", help="the core benchmarks without Blender (make bench adds the Cycles and "
                                     "BVHTree rows): bake rays/s, relight times, errors")
    e.add_argument("--quick", action="store_true", help="a small version")
    e.add_argument("--out", default="out/bench-core", help="output folder (make bench writes out/bench)")
    e.set_defaults(run=cmd_bench)

    f = sub.add_parser("train", help="fit the scene model to a bake (the per-scene fine-tune; it tries the shipped "
                                      "transport base first); resumes")
    f.add_argument("bake", help="a .nbfbake.npz file")
    f.add_argument("--kind", choices=("diffuse", "glossy"), default="diffuse")
    f.add_argument("--camera", type=float, nargs=3, metavar=("X", "Y", "Z"), help="glossy: the camera position")
    f.add_argument("--epochs", type=int, default=neural_epochs())
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--glossy-core", type=int, default=neural_glossy_core(),
                   help="glossy: directions of each texel's lobe kept exactly (0: none)")
    f.add_argument("--no-base", action="store_true",
                   help="do not try the shipped transport base: start at the scene's PCA with Phi = 0 (what "
                        "the fit also does where the base lowers its start by less than 1%%)")
    f.add_argument("--json", action="store_true", help="progress as JSON lines on stdout")
    f.add_argument("--cancel-file", help="stop (keeping a checkpoint) as soon as this file exists")
    f.add_argument("--checkpoint", help="checkpoint path (default: OUT.checkpoint); resumed when present")
    f.add_argument("--config", help="the fit configuration as JSON (neural.FitConfig fields); overrides --epochs/--seed/--glossy-core/--no-base")
    f.add_argument("--out", default="out/train/scene.safetensors", help="the model file")
    f.set_defaults(run=cmd_train)

    t = sub.add_parser("pretrain", help="train the paper-form networks on procedural maps (training HDRIs only)")
    t.add_argument("--mode", choices=("dpi", "tpi", "rotation"), default="dpi")
    t.add_argument("--n", type=int, default=32, help="octahedral map side (16, 32, 64, 128)")
    t.add_argument("--steps", type=int, default=2000)
    t.add_argument("--batch", type=int, default=32)
    t.add_argument("--lr", type=float, default=1e-4)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--lights", type=int, default=256, help="light maps in the pool")
    t.add_argument("--maps", type=int, default=512, help="visibility/transport/BRDF maps in the pool")
    t.add_argument("--json", action="store_true", help="progress as JSON lines on stdout")
    t.add_argument("--out", default="out/train/model.safetensors", help="checkpoint (resumed when present)")
    t.set_defaults(run=cmd_pretrain)

    r = sub.add_parser("pretrain-rotation", help="train the rotation network R of the light latent (training "
                                                 "HDRIs only); the shipped one is nbf_addon/data/rotation_base.safetensors")
    r.add_argument("--steps", type=int, default=1000)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--lr", type=float, default=1e-4)
    r.add_argument("--skies-per-rotation", type=int, default=4, help="skies rotated by each of a step's 4 rotations")
    r.add_argument("--kernel-only", action="store_true", help="train the kernel g only, not the mixing layer P")
    r.add_argument("--validate-on", default="studio", choices=tuple(envmap.TRAINING_HDRIS) + ("none",),
                   help="the training HDRI left out of training, whose rotated sky picks the weights kept "
                        "(default studio; none: held-out rotations of all five)")
    r.add_argument("--json", action="store_true", help="progress as JSON lines on stdout")
    r.add_argument("--out", default="out/train/rotation.safetensors", help="the model file")
    r.set_defaults(run=cmd_pretrain_rotation)

    b = sub.add_parser("pretrain-transport", help="train the transport base that train tries first, on procedural "
                                                  "receivers; the shipped ones are nbf_addon/data/transport_base_*.safetensors")
    b.add_argument("--kind", choices=("diffuse", "glossy"), default="diffuse")
    b.add_argument("--rows", type=int, default=16384, help="procedural receivers (rows of 64^2 directions)")
    b.add_argument("--epochs", type=int, default=neural_epochs())
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--json", action="store_true", help="progress as JSON lines on stdout")
    b.add_argument("--out", help="the base file, resumed from OUT.checkpoint (default out/train/transport_base_KIND.safetensors)")
    b.set_defaults(run=cmd_pretrain_transport)

    u = sub.add_parser("encode", help="write the latent texture of a bake under a scene model")
    u.add_argument("bake", help="a .nbfbake.npz file")
    u.add_argument("--model", required=True, help="the scene model (from train)")
    u.add_argument("--out", default="out/encode/latents.exr", help="the latent texture (.exr)")
    u.set_defaults(run=cmd_encode)
    return p


class OneLineParser(argparse.ArgumentParser):
    """Usage mistakes (an unknown option or choice, a missing argument) as one line `nbf: ...` and
    exit 2, as every other bad input is; --help still prints the usage."""

    def error(self, message):
        command = self.prog.removeprefix("python -m nbf_addon").strip()
        self.exit(2, f"nbf: {command + ': ' if command else ''}{message} (--help lists the options)\n")


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.run(args)
    except InputError as e:
        print(f"nbf: {e}", file=sys.stderr)
        return 2
    except (Cancelled, KeyboardInterrupt):
        print("nbf: cancelled; earlier results are intact", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

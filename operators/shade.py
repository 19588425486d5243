"""nbf.shade: shade the baked objects under scene.nbf's environment and rotation."""
from __future__ import annotations

import copy
import os
import time
import zlib

import numpy as np

import bpy

from ..nbf_addon import bases, envmap, limits, neural, sphere
from ..nbf_addon import sun as sun_light
from ..nbf_addon.bake import BakeResult
from ..nbf_addon.errors import InputError
from ..nbf_addon.glossy import GlossyReferenceShader, GlossyTransport
from ..nbf_addon.shade import ReferenceShader, to_texture
from . import common, extract
from .neural import GlossyTexels

# Loaded bakes and their transport matrices, keyed by file path and modification time, so a
# relight after a rotation change costs one matrix product, not a file read.
_BAKES: dict = {}
_GLOSSY: dict = {}
_SHADERS: dict = {}
_NEURAL: dict = {}
_LIGHTS: dict = {}
_TRACES: dict = {}  # object name -> ((bake id, content hash), sun.SunTrace): ray origins and the occluders' BVH


def _file_key(path: str):
    st = os.stat(path)
    return (st.st_mtime_ns, st.st_size, st.st_ino)  # an atomic rewrite is a new inode


def bake_of(obj) -> tuple[str, BakeResult]:
    """(path, BakeResult) of obj's bake file, cached until the file changes."""
    path = common.resolve(obj.nbf.bake_file)
    if not path or not os.path.isfile(path):
        raise InputError(f"'{obj.name}' has no bake: run Bake Transport (nbf.bake_transport) first")
    mtime = _file_key(path)
    cached = _BAKES.get(path)
    if cached is None or cached[0] != mtime:
        cached = _BAKES[path] = (mtime, BakeResult.load(path))
    return path, cached[1]


def remember_bake(path: str, bake: BakeResult) -> None:
    """A bake just saved at `path`: the cache holds it under the file's new key, as bake_of would
    after reading it back."""
    _BAKES[path] = (_file_key(path), bake)


def _neural_files(obj, kind: str) -> tuple[str, str]:
    model_prop, latent_prop = ("model_file", "latent_file") if kind == "diffuse" else \
        ("glossy_model_file", "glossy_latent_file")
    model, latents = common.resolve(getattr(obj.nbf, model_prop)), common.resolve(getattr(obj.nbf, latent_prop))
    if not model or not os.path.isfile(model):
        raise InputError(f"'{obj.name}' has no {kind} neural model: run Bake Neural Basis (or Train, then Encode)")
    if not latents or not os.path.isfile(latents):
        raise InputError(f"'{obj.name}' has no {kind} latent texture: run Encode (nbf.encode)")
    return model, latents


class _NoDiffuse:
    """The diffuse part of an object without diffuse texels: nothing to compute."""

    floats_used = 0

    def __init__(self, bake):
        self.bake, self.n = bake, bake.direction_res

    def shade(self, light):
        return np.zeros((self.bake.n_texels, 3), np.float32)


def _check_model(name, bake, model, camera=None):
    """The model of object `name` was fitted to this very bake (and, for glossy, the camera it
    recorded): a re-bake after an edit makes the model and its latents stale, which must not shade
    silently."""
    from .neural import _config_dict

    if model.source_hash != neural.source_key(bake, model.kind, camera, neural.FitConfig(**_config_dict(model))):
        raise InputError(f"'{name}': its {model.kind} neural model was trained on an earlier bake: "
                         "run Bake Neural Basis (or Train, then Encode) again")


def _texel_terms(obj, kind, bake, source, camera=None):
    """obj's NeuralShader of `kind` over `source`. Its cached texel terms [z, h(z)] (the latent
    file read and the residual network run, most of a shader's cost) are kept across a bake that
    changed colours only, since the albedo and tint multiply outside them: keyed by the model and
    latent files, the camera, and what the functions depend on (`neural.transport_key`)."""
    return _texel_terms_plan(obj, kind, bake, camera)(source)


def _texel_terms_plan(obj, kind, bake, camera=None):
    """What _texel_terms reads from Blender, read now; the returned build(source) touches no bpy
    data, so a worker thread may run it."""
    model_path, latent_path = _neural_files(obj, kind)
    key = (kind, _file_key(model_path), _file_key(latent_path), camera, neural.transport_key(bake, kind))
    name = obj.name
    for k in list(_NEURAL):  # a snapshot: a worker thread may add entries meanwhile
        if k[0] not in bpy.data.objects:
            _NEURAL.pop(k, None)  # objects deleted or renamed since
    from . import live

    generation = live._GENERATION[0]  # a file load, or the extension disabled, since: not kept

    def build(source):
        cached = _NEURAL.get((name, kind))
        if cached is None or cached[0] != key:
            model = neural.SceneModel.load(model_path)
            trained_camera = model.info.get("camera") if kind == "glossy" else None
            _check_model(name, bake, model, trained_camera)
            if kind == "glossy" and (trained_camera is None or tuple(trained_camera) != tuple(camera)):
                latents = None  # the camera moved since Train: the same model, re-encoded toward the new view
            else:
                # a glossy latent texture covers the glossy texels only
                latents = neural.read_latents(latent_path, GlossyTexels(bake) if kind == "glossy" else bake, model)
            terms = neural.NeuralShader(source, model, latents)
            terms.source = None  # the terms only: each shade gets this bake's source (its albedo)
            cached = (key, terms)
            if generation == live._GENERATION[0]:  # a worker finishing after a load keeps nothing
                _NEURAL[(name, kind)] = cached
        shader = copy.copy(cached[1])
        shader.source = source  # this bake's albedo (or tint)
        return shader

    return build


def _neural_shader(obj, bake):
    if not bake.has_diffuse:
        return _NoDiffuse(bake)
    shader = _texel_terms(obj, "diffuse", bake, bake)
    shader.bake = bake
    return shader


def shader_for(obj, method: str = "REFERENCE", budget: int = 192, sun_core: int | None = None,
               sun_visibility: str = "BITS", stale_ok: bool = False):
    """The shader of obj's bake for a method, cached until the bake file, the model or latent files
    (NEURAL) or the settings change. sun_core and sun_visibility: NEURAL's (scene.nbf.sun_core,
    None: the default; scene.nbf.sun_visibility), set on the cached shader, whose terms do not
    depend on them. stale_ok (the live pass while a setting is dragged): a compressed method's
    shader built at another budget of the same bake stands in for this budget's, which the settled
    pass builds off the UI thread (`basis_plan`): at 128^2 texels a Haar triple product or SG
    takes seconds to build."""
    # a setting typed past its bounds is refused by name, not clamped without a word
    if method == "NEURAL" and sun_core is not None:
        limits.check("Sun Core", int(sun_core), limits.CORE)
    elif method != "REFERENCE":
        limits.check("Budget", int(budget), limits.BUDGET)
    if method == "NEURAL":
        path, bake = bake_of(obj)
        mtime = _BAKES[path][0]
        key = (mtime,) + tuple(_file_key(p) for p in _neural_files(obj, "diffuse")) if bake.has_diffuse else (mtime,)
        shader = _SHADERS.get((path, method))
        if shader is None or shader[0] != key:
            shader = _SHADERS[(path, method)] = (key, _neural_shader(obj, bake))
        if hasattr(shader[1], "sun_core"):
            shader[1].sun_core = neural.SUN_CORE if sun_core is None else int(sun_core)
            shader[1].sun_visibility = sun_visibility
            shader[1].lazy_planes = not _viewport()
        return shader[1]
    slot, key, build = basis_plan(obj, method, budget)
    shader = _SHADERS.get(slot)
    if shader is None or shader[0] != key:
        if stale_ok and shader is not None and shader[0][0] == key[0]:
            return shader[1]  # the same bake at another budget
        shader = _SHADERS[slot] = (key, build())
    return shader[1]


def basis_plan(obj, method: str, budget: int):
    """(cache slot, key, build) of obj's shader for REFERENCE or a compressed method. The bake is
    read now; build() touches no bpy data, so a worker thread may run it. The key holds what the
    method keeps of the budget (bases.kept), so budgets that build the same shader share it."""
    path, bake = bake_of(obj)
    key = (_BAKES[path][0], 0 if method == "REFERENCE" else bases.kept(method, bake.direction_res, budget))

    def build():
        return ReferenceShader(bake) if method == "REFERENCE" else bases.make_shader(method, bake, budget)

    return (path, method), key, build


def _viewport() -> bool:
    """A UI session, where NEURAL's decoded sun planes are built by the live pass's worker
    (live._build_in_background) rather than by the relight that first needs them on the UI
    thread; until then its relights read the decoded values at the sun alone."""
    from . import live

    return live.interactive()


def cached_neural_terms(obj) -> tuple:
    """(diffuse, glossy): NEURAL's cached terms of obj (NeuralShader) that relights use now, each
    None where none is built."""
    diffuse = _SHADERS.get((common.resolve(obj.nbf.bake_file), "NEURAL"))
    diffuse = diffuse[1] if diffuse is not None and isinstance(diffuse[1], neural.NeuralShader) else None
    glossy = _GLOSSY.get(obj.name)
    glossy = getattr(glossy[1], "shader", None) if glossy is not None else None
    return diffuse, glossy if isinstance(glossy, neural.NeuralShader) else None


ORTHO_DISTANCE = 1e6  # an orthographic camera's glossy view point, this far back along its axis


def camera_position(scene):
    """The point glossy texels are shaded toward: a perspective camera's position, or for an
    orthographic camera a point ORTHO_DISTANCE back along its axis, so every texel sees it along
    the axis (within scene size / 1e6 radians), as an orthographic render does."""
    cam = scene.camera
    if cam is None:
        return None
    m = cam.matrix_world
    point = m.translation
    if cam.type == 'CAMERA' and cam.data.type == 'ORTHO':
        point = point + m.col[2].xyz.normalized() * ORTHO_DISTANCE  # the camera looks down its -Z
    return tuple(round(float(c), 6) for c in point)


def glossy_for(obj, scene, bake, stale_ok: bool = False):
    """obj's glossy shader toward the scene camera with scene.nbf's method, or None (diffuse only).

    REFERENCE is the exact TPI; the compressed methods compress the glossy transport toward this
    camera like the diffuse one (a camera move rebuilds them). stale_ok (the live pass between
    changes): when only the camera or the budget differs from the shader already built, that one
    is used, and the settled pass rebuilds it, off the UI thread."""
    if not bake.has_glossy:
        return None
    key, build = glossy_plan(obj, scene, bake)
    cached = _GLOSSY.get(obj.name)
    if cached is not None and (cached[0] == key or (stale_ok and _stands_in(cached[0], key))):
        return cached[1]
    shader = build()
    _GLOSSY[obj.name] = (key, shader)
    return shader


def _stands_in(a, b) -> bool:
    """Two glossy_plan keys that differ in their camera or their budget only: the same bake,
    method and neural files."""
    return a[0] == b[0] and a[2] == b[2] and a[4:] == b[4:]


def glossy_plan(obj, scene, bake):
    """(key, build) of obj's glossy shader toward the scene camera. What it needs from Blender is
    read now; build() touches no bpy data, so a worker thread may run it."""
    cam = camera_position(scene)
    if cam is None:
        raise InputError(f"'{obj.name}' has glossy materials: add a scene camera, the highlights are shaded "
                         "toward it")
    method, budget = scene.nbf.method, int(scene.nbf.budget)
    # which visibility planes relights read: the bits' or those decoded off the latent
    sun_planes = scene.nbf.sun_visibility if sun_core(scene) else None
    kept = 0 if method in ("REFERENCE", "NEURAL") else bases.kept(method, bake.direction_res, budget)
    key = (id(bake), cam, method, kept)
    terms = None
    if method == "NEURAL":
        key += tuple(_file_key(p) for p in _neural_files(obj, "glossy"))
        terms = _texel_terms_plan(obj, "glossy", bake, cam)

    def build():
        exact = GlossyReferenceShader(bake, cam)
        if method == "REFERENCE":
            if exact._fits:
                exact.matrix = exact.rows()  # here, not at the first shade: the worker's part
            return exact
        if method == "NEURAL":
            source = GlossyTransport(exact, cache=False)  # read at most once, toward a moved camera
            shader = terms(source)
            # the planes of the sun core's visibility, here rather than at the relight: the bake's
            # transposed bits, or the visibility decoded off the latent (a full decode)
            if shader._sun is not None and sun_planes == 'BITS':
                shader._sun._planes()
            elif shader._sun is not None and sun_planes == 'DECODED':
                shader.decoded_planes()
            return _Scattered(shader, source)
        source = GlossyTransport(exact)
        return _Scattered(bases.make_shader(method, source, budget), source)

    return key, build


class _Scattered:
    """A compressed glossy shader whose output is put back in the bake's texel order."""

    def __init__(self, shader, source):
        self.shader, self.source = shader, source

    def shade(self, light):
        return self.source.scatter(self.shader.shade(light))


def object_radiance(obj, scene, shader, light, stale_glossy: bool = False, sun=None) -> np.ndarray:
    """Diffuse (the chosen method; skipped for glossy-only objects) plus glossy radiance, plus the
    compact light `sun` (sun.Sun, taken out of `light`) traced at its true directions."""
    bake = shader.bake
    out = shader.shade(light) if bake.has_diffuse else np.zeros((bake.n_texels, 3), np.float32)
    glossy = glossy_for(obj, scene, bake, stale_ok=stale_glossy)
    if glossy is not None:
        terms = getattr(glossy, "shader", None)  # NEURAL's glossy terms: the Sun Core is a shade-time setting
        if isinstance(terms, neural.NeuralShader):
            terms.sun_core, terms.sun_visibility = sun_core(scene), scene.nbf.sun_visibility
            terms.lazy_planes = not _viewport()
        out = out + glossy.shade(light)
    if sun is not None and len(sun):
        out = out + traced_sun(obj, scene, bake, sun)
    # Shade and the live pass write only a finite result (docs/robustness.md)
    return bases.check_finite(out, obj.name)


def sun_core(scene) -> int:
    """NEURAL's Sun Core in effect: none where the sun is traced (its light has left the map). A
    value typed past its bounds is refused either way, by name."""
    limits.check("Sun Core", int(scene.nbf.sun_core), limits.CORE)
    return 0 if scene.nbf.sun_shadows == 'TRACED' else int(scene.nbf.sun_core)


def sun_tracer(bake) -> sun_light.SunTrace:
    """The bake's sun.SunTrace, kept until the bake changes (its ray origins and the occluders'
    BVH are built once)."""
    key = (id(bake), bake.content_hash)
    held = _TRACES.get(bake.object_name)
    if held is None or held[0] != key:
        held = _TRACES[bake.object_name] = (key, sun_light.SunTrace(bake))
    return held[1]


def traced_sun(obj, scene, bake, sun) -> np.ndarray:
    """(n_texels, 3): the sun's radiance, diffuse and glossy toward the scene camera, from shadow
    rays at its true directions under scene.nbf's rotation (docs/conventions.md, *Sun*)."""
    tracer = sun_tracer(bake)
    rotation = sphere.euler_xyz_matrix(tuple(float(a) for a in scene.nbf.rotation))
    rays = tracer.trace(sun, rotation)
    out = np.zeros((bake.n_texels, 3), np.float32)
    if bake.has_diffuse:
        out += bake.albedo * tracer.diffuse(rays)
    if bake.has_glossy:
        cam = camera_position(scene)
        rows = np.nonzero(np.any(bake.glossy_tint > 0, axis=1))[0]
        views = np.asarray(cam, np.float64) - bake.position[rows].astype(np.float64)
        views /= np.maximum(np.linalg.norm(views, axis=1, keepdims=True), 1e-12)
        out[rows] += bake.glossy_tint[rows] * tracer.glossy(rays, rows, views, bake.roughness[rows])
    return out


def light_map(scene, n: int) -> tuple[np.ndarray, list[str]]:
    """The environment of scene.nbf, rotated and resampled to an n x n octahedral map; where the
    sun is traced (Sun Shadows), the map less its compact lights (`lit`)."""
    return lit(scene, n)[:2]


def lit(scene, n: int) -> tuple:
    """(light, notes, sun): light_map's, and the compact lights (sun.Sun) it has taken out of its
    map to be traced, or None. The image's pixels are read once a call."""
    key, make = light_plan(scene, n)
    entry = _LIGHTS.get(n)  # read once: a worker thread may replace it meanwhile (live.settled)
    if entry is None or entry[0] != key:
        entry = _LIGHTS[n] = make()
    return entry[1:]


def image_content_key(name: str, filepath: str, equirect: np.ndarray) -> tuple:
    """What identifies an environment's pixels exactly (a crc of them): an image painted or edited
    in place keeps its name, size and file but gets a new key."""
    return (name, filepath, equirect.shape, zlib.crc32(np.ascontiguousarray(equirect).tobytes()))


def light_plan(scene, n: int):
    """(key, make) of light_map(scene, n): the image's pixels are read now, and make() resamples
    them into the cache entry (key, light, notes), touching no bpy data (a worker thread may run
    it)."""
    settings = scene.nbf
    image = settings.env_image
    equirect = extract.environment_equirect(image)
    rotation = tuple(round(float(a), 9) for a in settings.rotation)
    from . import live

    network = live.uses_network_rotation(scene)  # NEURAL's light latent rotated by R (lightcode)
    image_key = live.image_state(image)
    content = image_content_key(image.name, image.filepath_raw, equirect)
    traced = settings.sun_shadows == 'TRACED'
    key = content + (rotation, network, traced)
    name = image.name
    generation = live._GENERATION[0]

    def make():
        clean = envmap.sanitize(equirect)
        notes = []
        if clean.nonfinite:
            notes.append(f"environment '{name}': {clean.nonfinite} NaN/Inf texels treated as black")
        resampler, sun, rest = _environment(content + (traced,), clean.radiance, n, traced)
        if sun is not None:
            notes += sun.notes
        if network and traced:  # R rotates the latent of the map less its traced lights
            light = _rest_code(content, n, rest).light(sphere.euler_xyz_matrix(rotation))
        elif network:
            live.wait_fast_build("code", image_key, n)  # a drag's worker building this code: not twice
            code = live.light_code(image_key, n, equirect, content, generation)
            light = code.light(sphere.euler_xyz_matrix(rotation))
        else:
            light = resampler.light(sphere.euler_xyz_matrix(rotation))
        return key, light, notes, sun

    return key, make


_ENVIRONMENTS: dict = {}  # (pixels' key, sun shadows, n) -> (resampler, sun, rest): the last few environments
_ENVIRONMENTS_KEPT = 4


def _environment(content, radiance, n: int, traced: bool):
    """(envmap.FastRotation, sun.Sun or None, the map it rotates) of an environment at n x n
    directions, built once: where the sun is traced, its compact lights leave the map first. Each rotation then costs a
    gather of a finer map made by the exact splat (128^2, or 2n above 64^2), its brightest texels splatted
    exactly and every colour's integral kept (docs/conventions.md, *Environment import*):
    about 10 ms at 128^2 directions against seconds for a full splat."""
    key = (content, n)
    held = _ENVIRONMENTS.get(key)
    if held is None:
        sun = None
        if traced:  # its compact lights leave the map, to be traced at their true directions
            radiance, sun = sun_light.split(radiance, n)
        held = (envmap.FastRotation(radiance, n, preserve_energy=True), sun, radiance)
        while len(_ENVIRONMENTS) >= _ENVIRONMENTS_KEPT:  # list(): a worker thread may insert meanwhile
            _ENVIRONMENTS.pop(list(_ENVIRONMENTS)[0], None)
        _ENVIRONMENTS[key] = held
    return held


_REST_CODES: dict = {}  # (pixels' key, n) -> lightcode.LightCode of the map less its traced lights


def _rest_code(content, n: int, rest):
    """R's light latent of an environment less its traced lights (Light Rotation: Rotate Latent
    with Sun Shadows: Traced), the last one kept."""
    from ..nbf_addon import lightcode

    key = (content, n)
    code = _REST_CODES.get(key)
    if code is None:
        code = lightcode.LightCode(rest, n)
        _REST_CODES.clear()
        _REST_CODES[key] = code
    return code


def stale_notes(context, objects) -> list[str]:
    """Objects whose geometry, materials, occluders or settings changed since their bake."""
    from .bake_transport import scene_state

    states, _ = scene_state(context, objects)
    return [f"'{obj.name}' changed since it was baked (geometry, materials, occluders or settings): "
            "the shading is stale, bake again" for obj, _, key in states if obj.nbf.content_hash != key]


def lobe_core_notes(scene, objects) -> list[str]:
    """Objects whose glossy model keeps another Lobe Core than the panel's: the setting applies
    when the model is trained (Train, Bake Neural Basis), and Shade uses the model as it is."""
    if scene.nbf.method != "NEURAL":
        return []
    notes = []
    for obj in objects:
        path = common.resolve(obj.nbf.glossy_model_file)
        if not path or not os.path.isfile(path):
            continue
        kept = neural.stored_info(path).get("config", {}).get("glossy_core")
        if kept is not None and int(kept) != int(scene.nbf.glossy_core):
            notes.append(f"'{obj.name}': its glossy model keeps a Lobe Core of {kept}, the panel says "
                         f"{scene.nbf.glossy_core}: run Bake Neural Basis (or Train) to apply it")
    return notes


def shade_objects(context, objects) -> tuple[str, list[str]]:
    scene = context.scene
    method = scene.nbf.method
    # everything is computed first, so a failure leaves every earlier result untouched
    t0 = time.perf_counter()
    shaders = [(obj, shader_for(obj, method, int(scene.nbf.budget), sun_core(scene), scene.nbf.sun_visibility))
               for obj in objects]
    notes = []
    results = []
    notes += stale_notes(context, objects) + lobe_core_notes(scene, objects)
    lights = {}  # direction_res -> (light, notes): the environment read once for the objects that share one
    for obj, shader in shaders:
        foreign = common.foreign_bake(obj, shader.bake)
        if foreign:
            raise InputError(foreign)
        if shader.n not in lights:
            lights[shader.n] = lit(scene, shader.n)
        light, light_notes, sun = lights[shader.n]
        notes += [n for n in light_notes if n not in notes]
        if sun is not None and len(sun) and not shader.bake.can_trace_sun:
            raise InputError(f"'{obj.name}': its bake predates traced sun shadows: run Bake Transport again "
                             "(or set Sun Shadows to Direction Cells)")
        results.append((obj, shader, object_radiance(obj, scene, shader, light, sun=sun)))
    for obj, shader, radiance in results:
        image = common.write_result_image(obj, to_texture(shader.bake, radiance))
        common.wire_material(obj, image, obj.nbf.uv_map or obj.data.uv_layers.active.name)
    if results and not scene.render.use_lock_interface:
        # the live pass re-shades each frame of an animation render from its frame-change handler,
        # which runs on the render thread; Blender's handler documentation asks for a locked
        # interface then, or the viewport may read the images while they are written
        scene.render.use_lock_interface = True
        notes.append("Render > Lock Interface turned on: NBF re-shades each frame of an animation render, "
                     "which is safe only with the interface locked")
    from . import live

    live.wrote(scene, objects)
    if set(live.shaded_objects(scene)) <= set(objects):
        live.remember(scene)  # every shaded object now has the exact light
    else:
        live.forget(scene)  # the others still hold an interactive approximation
    ms = (time.perf_counter() - t0) * 1e3
    texels = sum(s.bake.n_texels for _, s in shaders)
    suns = [s.summary for _, _, s in lights.values() if s is not None and len(s)]
    # a traced sun reads one number a texel more: its triangle, which places the footprint's rays
    sun_float = ", +1 for the traced sun" if suns else ""
    budget = "" if method == "REFERENCE" else f" ({shaders[0][1].floats_used} floats a texel{sun_float})"
    traced = f"; {suns[0]}" if suns else ""
    return f"Shaded {len(objects)} object(s), {texels} texels, {method}{budget} in {ms:.0f} ms{traced}", notes


class NBF_OT_shade(common.Reported, bpy.types.Operator):
    """Shade the selected baked meshes with the current environment, rotation and method"""

    bl_idname = "nbf.shade"
    bl_label = "Shade"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return context.scene is not None

    def _execute(self, context):
        message, notes = shade_objects(context, common.selected_meshes(context))
        return self.done(context, message, notes)


class NBF_OT_show_own_material(common.Reported, bpy.types.Operator):
    """Make the selected meshes' own material outputs active again (Shade shows the NBF result again)"""

    bl_idname = "nbf.show_own_material"
    bl_label = "Show Own Material"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return context.scene is not None

    def _execute(self, context):
        objects = common.selected_meshes(context)
        for obj in objects:
            common.unwire_material(obj)
        return self.done(context, f"{len(objects)} object(s) show their own material; Shade shows NBF again")


CLASSES = (NBF_OT_shade, NBF_OT_show_own_material)

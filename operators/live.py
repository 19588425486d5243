"""The driver pass: re-shade the baked objects whenever the light changes.

- Property update callbacks on scene.nbf's env_image, rotation, method, budget, light rotation and
  sun core (the N-panel and Python assignments).
- A frame_change_post handler for keyframes and drivers, which the animation system writes without
  calling update callbacks: F12, `blender -b -a` and Viewport Render Animation render each frame
  under its own rotation, with the exact light (`rendering`).
- render_init / render_complete / render_cancel handlers mark a render a script starts (no render
  job), so that its frames take the exact light too.
- A depsgraph_update_post handler notices camera moves, and edits of the environment image. Once
  nothing has changed for SETTLE_S, a timer re-shades exactly: the glossy highlights toward the
  moved camera, and the exact light in place of the interactive approximation, so a still F12
  render and a saved file hold the exact result (viewport sessions only: in background mode
  timers never fire and every update is exact). What takes long there (the exact light resample,
  glossy shaders toward a moved camera, a compressed method's shader at a dragged Budget: seconds
  for a Haar triple product or SG at 128^2 texels) is built by a worker thread first, so the
  viewport stays responsive; until then the last glossy shader, or the last budget's, stands in.
- A key of everything that decides the light (environment, rotation, method, budget, NEURAL's sun
  core, and the camera when an object is glossy) is kept per scene: when nothing changed, nothing
  is recomputed.

Interactive updates use envmap.FastRotation (a few ms a rotation, shading within a few percent of the
exact resample); background runs and renders use the exact resample. With NEURAL and Light Rotation
'Rotate Latent (R)' both use the light latent rotated by the rotation network (lightcode.LightCode).
A newly picked environment's fast light (or light latent) is built by a worker thread when a setting
is dragged in the viewport (about a second for a bundled map); the settled pass shades exactly
meanwhile. Frame changes build it in place, so playback and scripted renders never show an old light.
Only objects shaded before (their NBF_<object> image exists) are re-shaded.
"""
from __future__ import annotations

import functools
import os
import sys
import threading
import time

import numpy as np

import bpy
from bpy.app.handlers import persistent

from ..nbf_addon import envmap, sphere
from ..nbf_addon.errors import InputError
from ..nbf_addon.shade import to_texture
from . import common, extract

BUDGET_METHODS = ("PCA", "SH", "HAAR", "HAAR_TPI", "SG")  # the methods whose storage scene.nbf.budget sets
_LAST_KEY: dict = {}  # scene pointer -> light key of the last re-shade
_FAST: dict = {}  # (image key, n) -> FastRotation
STATS = {"reshades": 0, "skipped": 0, "deferred": 0}


def shaded_objects(scene) -> list:
    return [o for o in scene.objects if o.type == 'MESH' and getattr(o, "nbf", None) is not None
            and o.nbf.bake_file and (common.result_image_name(o) in bpy.data.images or _follow_rename(o))]


def _follow_rename(obj) -> bool:
    """An object renamed since it was shaded: its material still shows NBF_<old name>, and no object
    has that name now. The image takes the new name, so the live pass keeps shading it (a copy of
    a shaded object, whose original still has the name, is not one: it has a bake of its own to
    make). True when renamed."""
    for slot in obj.material_slots:
        tree = slot.material.node_tree if slot.material is not None else None
        node = tree.nodes.get("NBF Texture") if tree is not None else None
        image = getattr(node, "image", None)
        if image is not None and image.name.startswith("NBF_") and not common.result_image_owned(image.name) \
                and common.result_image_name(obj) not in bpy.data.images:
            image.name = common.result_image_name(obj)
            return image.name == common.result_image_name(obj)
    return False


def image_state(image) -> tuple:
    """What identifies an environment image's pixels cheaply: a reload of an edited file changes
    its time, a paint stroke makes it dirty, a colour-space change is a change."""
    path = bpy.path.abspath(image.filepath_raw) if image.filepath_raw else ""
    mtime = os.path.getmtime(path) if path and os.path.isfile(path) else 0.0
    return (image.name, path, mtime, tuple(image.size), image.is_dirty, image.colorspace_settings.name,
            image.packed_file.size if image.packed_file else 0)


def has_glossy(scene) -> bool:
    """Whether a shaded object has glossy texels (the camera decides their highlights)."""
    from .shade import bake_of

    for obj in shaded_objects(scene):
        try:
            if bake_of(obj)[1].has_glossy:
                return True
        except InputError:  # its bake is gone: reshade says so, and shades the others
            continue
    return False


def light_key(scene):
    s = scene.nbf
    image = s.env_image
    image_key = None if image is None else image_state(image)
    from .shade import camera_position

    # the camera position matters to glossy highlights only: a diffuse scene ignores camera moves
    camera = camera_position(scene) if has_glossy(scene) else None
    budget = int(s.budget) if s.method in BUDGET_METHODS else None  # NEURAL and REFERENCE have no budget
    # NEURAL's sun core, and where its visibility comes from (nothing, with no sun core)
    sun_core = (int(s.sun_core), s.sun_visibility if s.sun_core else None) \
        if s.method == "NEURAL" and s.sun_shadows == 'CELLS' else None  # a traced sun leaves no core
    return (image_key, tuple(round(float(a), 7) for a in s.rotation), s.method, budget, camera,
            uses_network_rotation(scene), sun_core, s.sun_shadows)


def uses_network_rotation(scene) -> bool:
    """NEURAL with Light Rotation 'Rotate Latent (R)': the light comes from lightcode.LightCode."""
    return scene.nbf.method == 'NEURAL' and scene.nbf.light_rotation == 'NETWORK'


_CODES: dict = {}  # (image key, n) -> lightcode.LightCode, one environment at a time


def light_code(image_key, n: int, equirect, content, generation=None, wanted=None):
    """The environment's light latent for R, kept per image and direction_res. `content` identifies
    the pixels `equirect` (shade.image_content_key): a cached code of other pixels (the image was
    edited in place) is rebuilt. A worker thread may call this (it touches no bpy data); it passes
    the `generation` of its plan, and a code built before a file load is not kept."""
    from ..nbf_addon import lightcode

    code = _CODES.get((image_key, n))
    if code is None or getattr(code, "content", None) != content:
        code = lightcode.LightCode(envmap.sanitize(equirect).radiance, n)
        code.content = content
        if _keep(image_key, generation, wanted):
            for k in [k for k in list(_CODES) if k[0] != image_key]:
                _CODES.pop(k, None)
            _CODES[(image_key, n)] = code
    return code


_FAST_BUILDS: dict = {}  # (kind, image key, n) -> the worker thread building that interactive light
_FAST_WANTED: dict = {}  # kind ("fast", "code") -> the image key the UI asked for last
_FAST_FAILED: set = set()  # (kind, image key, n) whose build failed: built in place then, which says why


def _fast_light(scene, n: int, defer: bool = False):
    """The interactive light: an (n^2, 3) map from the fast rotation, or with R a
    lightcode.RotatedLight, which NEURAL projects without decoding (np.asarray decodes it).

    Building it for a newly picked environment takes about a second for a bundled 1024 x 512 HDRI
    (benchmarks/live_step.py) and more at 4K. With `defer` (a setting dragged in a viewport
    session) a worker thread builds it, one at a time, and this returns None until it is cached:
    the UI stays responsive, and the settled pass shades exactly meanwhile. Frame changes
    (playback, a scripted render) and background mode build it here."""
    image = scene.nbf.env_image
    image_key = image_state(image)
    rotation = sphere.euler_xyz_matrix(scene.nbf.rotation)
    network = uses_network_rotation(scene)  # a few ms more than the fast rotation, and the light Shade gives
    kind = "code" if network else "fast"
    cached = (_CODES if network else _FAST).get((image_key, n))  # a drag reads no pixels (the settle checks them)
    if cached is None:
        key = (kind, image_key, n)
        defer = defer and interactive() and key not in _FAST_FAILED
        if defer:
            _FAST_WANTED[kind] = image_key
            if any(t.is_alive() for k, t in list(_FAST_BUILDS.items()) if k[0] == kind):
                return None  # one build at a time (this one, or an earlier pick's): a later event starts it
        pixels = extract.environment_equirect(image)
        if network:
            from .shade import image_content_key

            build = functools.partial(light_code, image_key, n, pixels,
                                      image_content_key(image.name, image.filepath_raw, pixels))
        else:
            build = functools.partial(_store_fast, image_key, n, pixels)
        if defer:
            thread = threading.Thread(target=_run_fast_build, args=(key, build, _GENERATION[0]),
                                      name="NBF fast light", daemon=True)
            for k in [k for k, t in list(_FAST_BUILDS.items()) if not t.is_alive()]:
                _FAST_BUILDS.pop(k, None)
            _FAST_BUILDS[key] = thread
            thread.start()
            return None
        cached = build()
    return cached.rotated(rotation) if network else cached.light(rotation)


def _run_fast_build(key, build, generation: int) -> None:
    """A worker's build of an interactive light: kept if the UI still wants that environment and no
    file was loaded meanwhile; a failure is remembered (the next update builds it in place, and
    says why)."""
    kind, image_key, _ = key
    if _FAST_WANTED.get(kind) != image_key:
        return  # another environment was picked before this build started
    try:
        build(generation, wanted=kind)
    except Exception:  # noqa: BLE001
        _FAST_FAILED.add(key)


def _keep(image_key, generation, wanted) -> bool:
    """Whether a built light is cached: not when a file was loaded since (`generation`), nor, for a
    worker's interactive light (`wanted`), when another environment was picked meanwhile."""
    return ((generation is None or generation == _GENERATION[0])
            and (wanted is None or _FAST_WANTED.get(wanted) == image_key))


def _store_fast(image_key, n: int, pixels, generation=None, wanted=None):
    """Build the FastRotation of these pixels and keep it (see _keep). A worker thread may call this."""
    fast = envmap.FastRotation(envmap.sanitize(pixels).radiance, n)
    if _keep(image_key, generation, wanted):
        for k in [k for k in list(_FAST) if k[0] != image_key]:
            _FAST.pop(k, None)  # one environment at a time (one fine map per direction_res): they are large
        _FAST[(image_key, n)] = fast
    return fast


def wait_fast_build(kind: str, image_key, n: int) -> None:
    """Wait for the worker building this interactive light, if one is (its result is then cached)."""
    thread = _FAST_BUILDS.get((kind, image_key, n))
    if thread is not None and thread is not threading.current_thread():
        thread.join()


def reshade(scene, exact: bool, stale_glossy: bool = False) -> bool:
    """Re-shade the scene's shaded objects if the light changed; True when it did work.
    stale_glossy (a setting dragged in the viewport): a glossy shader built toward the previous
    camera, and a compressed method's shader built at the previous budget, stand in for the
    current ones, which the settled pass builds off the UI thread. Frame changes never pass it,
    so an animated camera's highlights follow every frame."""
    from . import shade as shade_op

    objects = shaded_objects(scene)
    if not objects or scene.nbf.env_image is None:
        STATS["skipped"] += 1
        return False
    key = light_key(scene)
    last = _LAST_KEY.get(scene.as_pointer())
    # an exact result also satisfies an interactive request; an object in two scenes has one NBF
    # image, which holds the light of the scene that wrote it last
    if last in ((key, exact), (key, True)) and not _written_by_another(scene, objects):
        STATS["skipped"] += 1
        return False
    lights = {}  # direction_res -> the light: objects that share one read (and rotate) it once
    skipped = []  # an object this method cannot shade (no model, a lost bake) keeps its texture
    shaded = 0
    deferred = False  # an object whose interactive light a worker is building: the settle shades it
    for obj in objects:
        try:
            shader = shade_op.shader_for(obj, scene.nbf.method, int(scene.nbf.budget), shade_op.sun_core(scene),
                                         scene.nbf.sun_visibility, stale_ok=stale_glossy and not exact)
        except InputError as e:
            skipped.append(str(e))
            continue
        foreign = common.foreign_bake(obj, shader.bake)
        if foreign:
            skipped.append(foreign)
            continue
        # the light is the scene's: an error there (an unreadable environment) stops the pass
        if shader.n not in lights:  # read (and rotated) once a pass for each direction resolution
            # the exact pass's light leaves out the compact lights that it traces
            lights[shader.n] = (shade_op.lit(scene, shader.n) if exact else
                                (_fast_light(scene, shader.n, defer=stale_glossy), None, None))
        light, _, sun = lights[shader.n]
        if light is None:  # only the interactive light is deferred
            deferred = True
            continue
        # the exact pass traces the compact lights that its map has left out; the interactive one
        # keeps them in its map's cells, which stand in while a rotation is dragged
        if sun is not None and len(sun) and not shader.bake.can_trace_sun:
            skipped.append(f"'{obj.name}': its bake predates traced sun shadows: Bake Transport again")
            continue
        try:
            radiance = shade_op.object_radiance(obj, scene, shader, light, stale_glossy=stale_glossy and not exact,
                                                sun=sun)
        except InputError as e:
            skipped.append(str(e))
            continue
        common.write_result_image(obj, to_texture(shader.bake, radiance), pack=False)
        _WRITER[common.result_image_name(obj)] = scene.as_pointer()
        shaded += 1
    if deferred:  # not all of it is this key's light yet: the settled pass shades it exactly
        STATS["deferred"] += 1
        if not shaded and not skipped:
            return False
    else:
        _LAST_KEY[scene.as_pointer()] = (key, exact)
    STATS["reshades"] += 1
    if skipped:
        _say_skipped(scene, "Live update skipped: " + "; ".join(skipped))
    else:  # a skip said before is over
        _SAID.pop(scene.as_pointer(), None)
        if scene.nbf.last_report.startswith("Live update skipped"):
            scene.nbf.last_report = ""
    return True


_SAID: dict = {}  # scene pointer -> the last skip message printed in background mode


def _say_skipped(scene, message: str) -> None:
    """Into the panel; in background mode (a render from the command line) also on stderr, once
    for as long as it stays the same, not once a frame."""
    scene.nbf.last_report = message
    if bpy.app.background and _SAID.get(scene.as_pointer()) != message:
        _SAID[scene.as_pointer()] = message
        print(f"NBF: {message}", file=sys.stderr)


_WRITER: dict = {}  # NBF image name -> pointer of the scene whose light it holds


def _written_by_another(scene, objects) -> bool:
    """Whether an object's NBF image holds another scene's light (the object is in both)."""
    me = scene.as_pointer()
    return any(_WRITER.get(common.result_image_name(o), me) != me for o in objects)


def forget(scene) -> None:
    _LAST_KEY.pop(scene.as_pointer(), None)


def remember(scene) -> None:
    """An explicit, exact shade happened: the live pass has nothing to redo for this light."""
    _LAST_KEY[scene.as_pointer()] = (light_key(scene), True)


def wrote(scene, objects) -> None:
    """Shade wrote these objects' NBF images under this scene's light."""
    for obj in objects:
        _WRITER[common.result_image_name(obj)] = scene.as_pointer()


def _safe_reshade(scene, exact, stale_glossy=False):
    # a handler or update callback must never raise into Blender: the reason goes to the panel
    try:
        reshade(scene, exact, stale_glossy)
    except InputError as e:
        scene.nbf.last_report = f"Live update skipped: {e}"
    except Exception as e:  # noqa: BLE001 - anything else, once, instead of a traceback every frame
        scene.nbf.last_report = f"Live update failed ({type(e).__name__}: {e}); use Shade to see the error"


# -- settling: once changes stop for SETTLE_S, a timer replaces the interactive approximation (a
# fast rotation of the light) with the exact shade, and re-shades glossy texels toward a camera
# moved in the viewport. Viewport sessions only: in background mode timers never fire, and every
# update there is exact already.
SETTLE_S = 0.3  # how long nothing changes before the exact re-shade
_PENDING: dict = {}  # scene name -> time.monotonic() of the last change not yet shaded exactly
_CAMERA_SEEN: dict = {}  # scene name -> last camera position seen by the depsgraph handler


def interactive() -> bool:
    """Timers run: a UI session (never in background mode, where bpy.app.timers do not fire)."""
    return not bpy.app.background


def _settle_later(scene) -> None:
    _PENDING[scene.name] = time.monotonic()
    if not bpy.app.timers.is_registered(settled):
        bpy.app.timers.register(settled, first_interval=SETTLE_S)


def settled():
    """Timer: the exact re-shade of each scene whose changes stopped SETTLE_S ago (nothing happens
    where the exact result is already shown: a diffuse scene's light key ignores the camera).

    What takes long, the exact light resample (about 0.2 s) and the glossy shaders toward a moved
    camera (0.85 s with NEURAL at 256^2 glossy texels, docs/benchmarks.md), is built by a worker
    thread first, so the viewport stays responsive; the re-shade runs at the first tick after it
    is done, unless something changed again meanwhile."""
    now = time.monotonic()
    for name, thread in list(_BUILDS.items()):
        if not thread.is_alive():
            del _BUILDS[name]
            scene = bpy.data.scenes.get(name)
            if scene is not None and name not in _PENDING:
                _safe_reshade(scene, exact=True)  # quick: what it needs is in the caches now
    for name, changed in list(_PENDING.items()):
        if now - changed >= SETTLE_S and name not in _BUILDS:
            del _PENDING[name]
            scene = bpy.data.scenes.get(name)
            if scene is not None and not _build_in_background(scene):
                _safe_reshade(scene, exact=True)
    return 0.1 if _PENDING or _BUILDS else None


_BUILDS: dict = {}  # scene name -> the worker thread building what its exact re-shade needs
_GENERATION = [0]  # counts file loads: a worker's results from before a load are dropped


def _build_in_background(scene) -> bool:
    """Start a worker thread on what the exact re-shade of `scene` needs and the caches lack; True
    when one started. The plans read Blender's data here, on the UI thread; the builds touch
    numpy only. A plan or build that fails leaves its cache empty, and the re-shade then runs it
    itself and reports the error."""
    from . import shade as shade_op

    builds = []
    try:
        if scene.nbf.env_image is None or _LAST_KEY.get(scene.as_pointer()) == (light_key(scene), True):
            return False  # the exact shade of this light is shown already
        bakes = []  # (object, bake): one whose bake is gone is left to the re-shade, which names it
        for obj in shaded_objects(scene):
            try:
                bakes.append((obj, shade_op.bake_of(obj)[1]))
            except InputError:
                continue
        for n in sorted({bake.direction_res for _, bake in bakes}):
            key, make = shade_op.light_plan(scene, n)
            seen = shade_op._LIGHTS.get(n)
            if seen is None or seen[0] != key:
                builds.append(functools.partial(_store, shade_op._LIGHTS, n, seen, _GENERATION[0], make))
        slots = set()  # a bake shared by two objects is built once
        for obj, bake in bakes:
            # a compressed method's shader at a budget a drag stood another budget's in for
            if scene.nbf.method != "NEURAL" and bake.has_diffuse:
                slot, key, build = shade_op.basis_plan(obj, scene.nbf.method, int(scene.nbf.budget))
                seen = shade_op._SHADERS.get(slot)
                if slot not in slots and (seen is None or seen[0] != key):
                    slots.add(slot)
                    make = functools.partial(_keyed, key, build)
                    builds.append(functools.partial(_store, shade_op._SHADERS, slot, seen, _GENERATION[0], make))
            rebuilt = False
            if bake.has_glossy:
                key, build = shade_op.glossy_plan(obj, scene, bake)
                seen = shade_op._GLOSSY.get(obj.name)
                if seen is None or seen[0] != key:  # a new glossy shader, with its sun planes
                    rebuilt = True
                    make = functools.partial(_keyed, key, build)
                    builds.append(functools.partial(_store, shade_op._GLOSSY, obj.name, seen, _GENERATION[0], make))
            # NEURAL's decoded sun planes, which relights on the UI thread do without until then
            # (a glossy shader built anew builds its own)
            diffuse, glossy = shade_op.cached_neural_terms(obj) if scene.nbf.method == "NEURAL" else (None, None)
            for terms in (diffuse, None if rebuilt else glossy):
                if terms is not None and terms.planes_wanted():
                    builds.append(terms.decoded_planes)
    except Exception:  # noqa: BLE001 - the re-shade will meet it again and say why
        return False
    if not builds:
        return False
    thread = threading.Thread(target=_run_builds, args=(builds,), name="NBF exact re-shade", daemon=True)
    _BUILDS[scene.name] = thread
    thread.start()
    return True


def _keyed(key, build):
    return key, build()


def _store(cache: dict, name, seen, generation: int, make) -> None:
    """cache[name] = make(), unless the UI thread replaced the entry meanwhile (a newer one) or a
    file was loaded since (its caches were cleared)."""
    entry = make()
    if cache.get(name) is seen and _GENERATION[0] == generation:
        cache[name] = entry


def _run_builds(builds) -> None:
    for build in builds:
        try:
            build()
        except Exception:  # noqa: BLE001 - left to the re-shade, which reports it on the UI thread
            pass


def on_setting_change(self, context):
    scene = self.id_data  # the scene that owns these settings, not necessarily the active one
    if isinstance(scene, bpy.types.Scene):
        _safe_reshade(scene, exact=not interactive(), stale_glossy=True)
        if interactive():
            _settle_later(scene)


@persistent
def on_undo(*_args):
    """Undo and redo restore the settings without their update callbacks, and not the NBF images'
    pixels (image buffers are not in the undo steps): re-shade every scene whose light key moved
    (the others cost one key). A running job's Busy line, which the undo took back, returns."""
    try:
        common.restore_running_busy()
    except Exception as e:  # noqa: BLE001 - a handler must never raise into Blender
        print(f"NBF: could not restore the Busy line after an undo: {type(e).__name__}: {e}")
    for scene in bpy.data.scenes:
        if getattr(scene, "nbf", None) is None or scene.nbf.env_image is None or not shaded_objects(scene):
            continue  # nothing of NBF's to re-shade: an undo in any file passes through here
        last = _LAST_KEY.get(scene.as_pointer())
        try:
            if last is not None and last[0] == light_key(scene):
                continue  # its light did not move (an object it shares with another scene keeps what it shows)
        except Exception:  # noqa: BLE001 - the re-shade meets it again and says why
            pass
        _safe_reshade(scene, exact=not interactive(), stale_glossy=True)
        if interactive():
            _settle_later(scene)


VIEWPORT_RENDER = ("RENDER_OT_opengl", "render.opengl")  # the operator's idname, in either spelling


_RENDERING = [False]  # between render_init and render_complete / render_cancel


@persistent
def on_render_init(*_args):
    _RENDERING[0] = True


@persistent
def on_render_end(*_args):
    _RENDERING[0] = False


def rendering(wm=None) -> bool:
    """A render runs, whose frames must hold the exact light: F12 or Render Animation (a render
    job), a render a script starts with bpy.ops.render.render() (no job: its render handlers say
    so), or View > Viewport Render Animation or Keyframes, the modal operator render.opengl, which
    runs no job and calls no render handler (it is found among the windows' modal operators)."""
    if _RENDERING[0] or bpy.app.is_job_running("RENDER"):
        return True
    wm = bpy.context.window_manager if wm is None else wm
    return any(op.bl_idname in VIEWPORT_RENDER for window in getattr(wm, "windows", ())
               for op in getattr(window, "modal_operators", ()))


@persistent
def on_frame_change(scene, depsgraph=None):
    render = rendering()
    _safe_reshade(scene, exact=not interactive() or render)
    if interactive() and not render:  # playback or scrubbing: exact once it stops
        _settle_later(scene)


def on_follow_camera(settings, _context) -> None:
    """Follow Camera turned on: a camera that moved while it was off is followed now (the settled
    pass re-shades where the camera differs from the one the glossy shade was made toward)."""
    scene = settings.id_data
    if settings.follow_camera and isinstance(scene, bpy.types.Scene) and interactive():
        _CAMERA_SEEN.pop(scene.name, None)
        _settle_later(scene)


_IMAGE_SEEN: dict = {}  # scene name -> image_state of its environment last seen by the depsgraph handler


def _environment_edited(scene, depsgraph) -> None:
    """An image changed: where it is the scene's environment (reloaded, its colour space changed, a
    paint stroke), the light is read again once the edits stop, as a Cycles world would show it.
    A stroke on an image already dirty keeps its image_state, so the last key is forgotten where
    the depsgraph names the image itself."""
    image = scene.nbf.env_image
    if image is None:
        return
    state = image_state(image)
    named = any(getattr(u.id, "original", u.id) == image for u in depsgraph.updates)
    if named or _IMAGE_SEEN.get(scene.name, state) != state:
        if named:
            _LAST_KEY.pop(scene.as_pointer(), None)
        _settle_later(scene)
    _IMAGE_SEEN[scene.name] = state


@persistent
def on_depsgraph_update(scene, depsgraph=None):
    """A camera move (the object, a parent, a constraint, lock-camera-to-view navigation) waits for
    the camera to settle, then glossy texels are shaded toward it; everything else costs one matrix
    read. Renders and frame changes have their own paths, so this only serves the viewport."""
    from .shade import camera_position

    if depsgraph is not None and interactive() and depsgraph.id_type_updated('IMAGE'):
        _environment_edited(scene, depsgraph)
    if not scene.nbf.follow_camera:
        return
    cam = camera_position(scene)
    if _CAMERA_SEEN.get(scene.name, cam) != cam and interactive():
        _settle_later(scene)
    _CAMERA_SEEN[scene.name] = cam


@persistent
def on_save(filepath="", *_args):
    """Pack the NBF textures that live updates changed, so the .blend holds what the viewport shows;
    on the first save of an unsaved file, bring its NBF files beside it (common.adopt_cache)."""
    try:
        common.adopt_cache(filepath if isinstance(filepath, str) else "")
    except OSError as e:  # a save must never fail for this: the files stay in the temporary cache
        print(f"NBF: could not copy the cache beside {filepath}: {e}")
    for image in bpy.data.images:
        if image.name.startswith("NBF_") and image.is_dirty:
            image.pack()


@persistent
def on_save_post(filepath="", *_args):
    common.adoption_done(filepath if isinstance(filepath, str) else "")


@persistent
def on_save_fail(filepath="", *_args):
    common.adoption_failed(filepath if isinstance(filepath, str) else "")  # a failed save changes nothing


def clear_caches(models: bool = False) -> None:
    """Forget every bake, shader, light and key the live pass and Shade hold (and with `models`,
    the neural models too): at a file load, and when the extension is disabled, so that its
    arrays do not stay in memory in a module Blender keeps imported."""
    from . import shade

    for cache in (_LAST_KEY, _WRITER, _FAST, _FAST_WANTED, _FAST_FAILED, _CODES, _CAMERA_SEEN,
                  _IMAGE_SEEN, _PENDING, _SAID, shade._BAKES, shade._SHADERS,
                  shade._GLOSSY, shade._LIGHTS, shade._TRACES, shade._ENVIRONMENTS, shade._REST_CODES) + (
                      (shade._NEURAL,) if models else ()):
        cache.clear()
    # the workers still running stay on record (their results are dropped: _GENERATION), so that
    # the next drag or settle waits for them rather than starting a second build beside them
    for builds in (_FAST_BUILDS, _BUILDS):
        for key in [k for k, t in list(builds.items()) if not t.is_alive()]:
            builds.pop(key, None)


@persistent
def on_load(*_args):
    _GENERATION[0] += 1
    _RENDERING[0] = False  # no render outlives a load
    clear_caches()
    # no job outlives a load (Blender cancels modal operators first), but a file saved while one
    # ran keeps its Busy text and progress, which would refuse every NBF job in the loaded file
    for scene in bpy.data.scenes:
        if scene.nbf.busy or scene.nbf.progress:
            scene.nbf.busy = ""
            scene.nbf.progress = 0.0


HANDLERS = ((bpy.app.handlers.frame_change_post, on_frame_change), (bpy.app.handlers.save_pre, on_save),
            (bpy.app.handlers.render_init, on_render_init), (bpy.app.handlers.render_complete, on_render_end),
            (bpy.app.handlers.render_cancel, on_render_end),
            (bpy.app.handlers.load_post, on_load), (bpy.app.handlers.depsgraph_update_post, on_depsgraph_update),
            (bpy.app.handlers.save_post, on_save_post), (bpy.app.handlers.save_post_fail, on_save_fail),
            (bpy.app.handlers.undo_post, on_undo),
            (bpy.app.handlers.redo_post, on_undo))


def register_handlers():
    unregister_handlers()
    for handlers, fn in HANDLERS:
        handlers.append(fn)


def unregister_handlers():
    for handlers, fn in HANDLERS:
        # by name, so handlers of a previous import of this module (reload scripts) go too
        for h in [h for h in handlers if getattr(h, "__name__", "") == fn.__name__
                  and getattr(h, "__module__", "").endswith("operators.live")]:
            handlers.remove(h)
    if bpy.app.timers.is_registered(settled):
        bpy.app.timers.unregister(settled)
    _GENERATION[0] += 1  # a running build's results are dropped, as after a load
    clear_caches(models=True)
    # the helper threads (R's sun splat, a share of each large dense relight), if anything started
    # them (the module is not imported otherwise)
    linalg = sys.modules.get(__package__.rpartition(".")[0] + ".nbf_addon.linalg")
    if linalg is not None:
        linalg.stop_helper()

"""nbf.bake_transport: per-texel visibility and diffuse transport of the selected meshes."""
from __future__ import annotations

import dataclasses
import os

import numpy as np

import bpy

from ..nbf_addon import bake as core_bake, io, limits
from ..nbf_addon.errors import InputError
from ..nbf_addon.glossy import roughness_floor
from ..nbf_addon.raster import rasterize
from . import common, extract


def scene_state(context, objects):
    """Extracted arrays of each object, its content hash (geometry, UVs, normals, materials,
    occluders and settings: what a bake depends on) and its visibility hash (the same without the
    materials: what the traced rays depend on). Raises InputError on bad input."""
    scene = context.scene
    settings = scene.nbf
    size, n = int(settings.texture_size), int(settings.direction_res)
    depsgraph = context.evaluated_depsgraph_get()
    occluders = extract.occluder_triangles(scene, context.view_layer, depsgraph)
    occluder_key = core_bake.content_hash(occluders)
    states = []
    for obj in objects:
        arrays = extract.receiver_arrays(obj, depsgraph)
        geometry = (arrays["positions"], arrays["uv"], arrays["normals"])
        # the other UV maps, which image textures may read (their albedo moves with them); an object
        # with one UV map keeps the key it had without them
        others = sorted(k for k in arrays["uv_maps"] if k != arrays["uv_name"])
        textures = {"uv_maps": others, "uv_render": arrays["uv_render"]} if others else {}
        key = core_bake.content_hash(*geometry, arrays["material_index"], extract.material_signature(obj),
                                     *(arrays["uv_maps"][k] for k in others), occluder=occluder_key,
                                     texture_size=size, direction_res=n, sun_trace=1, **textures)
        arrays["visibility_hash"] = core_bake.content_hash(*geometry, occluder=occluder_key, texture_size=size,
                                                           direction_res=n, kind="visibility", sun_trace=1)
        states.append((obj, arrays, key))
    return states, occluders


def unchanged(scene, obj, key: str) -> bool:
    """The object's bake file exists and was made from exactly this geometry, materials and settings."""
    path = common.resolve(obj.nbf.bake_file)
    return (bool(path) and path == common.bake_path(scene, obj) and obj.nbf.content_hash == key
            and core_bake.stored_hash(path) == key and common.reads_whole(path, core_bake.BakeResult.load))


def _materials(obj, arrays, samples, n, notes):
    albedo, tint, roughness, warnings = extract.texel_materials(obj, arrays["material_index"], samples,
                                                                arrays.get("uv_maps"), arrays.get("uv_render"))
    notes += warnings
    floor = roughness_floor(n)
    glossy = np.any(tint > 0, axis=1)
    if np.any(roughness[glossy] < floor):
        notes.append(f"'{obj.name}': glossy roughness below {floor:.2f} is shaded as {floor:.2f} at "
                     f"{n}x{n} directions; raise Direction Resolution for sharper highlights")
    return albedo, tint, roughness


def _rematerial(scene, obj, arrays, samples, key, n, notes) -> bool:
    """Only the materials changed since the object's bake: its visibility is kept and its
    albedo, glossy tint and roughness are written anew (no ray is traced). False: bake it."""
    path = common.resolve(obj.nbf.bake_file)
    if not path or path != common.bake_path(scene, obj) or not os.path.isfile(path):
        return False
    from . import shade

    try:
        _, old = shade.bake_of(obj)  # the shading pass's copy when the file is unchanged: no reload
    except InputError:
        return False
    if (not old.visibility_hash or old.visibility_hash != arrays["visibility_hash"]
            or not np.array_equal(old.texel_index, samples.texel_index)):
        return False
    albedo, tint, roughness = _materials(obj, arrays, samples, n, notes)
    new = dataclasses.replace(old, object_name=obj.name, albedo=albedo, glossy_tint=tint, roughness=roughness,
                              content_hash=key, stats={})
    new.memo.update(old.memo)  # the same read-only traced arrays: their keys hold (neural.transport_key)
    try:
        new.save(path)
    except OSError as e:
        raise InputError(f"cannot write the bake of '{obj.name}' to {path}: {e.strerror or e}; "
                         "the earlier bake is intact") from e
    shade.remember_bake(path, new)  # what was just written, without reading it back
    common.written_whole(path)
    obj.nbf.content_hash = key
    return True


def prepare_jobs(context, force: bool = False) -> tuple[list, list[str], list, list]:
    """Extract the scene and set up one BakeJob per selected mesh that changed since its bake.
    An object whose materials alone changed has them rewritten into its bake at once, without
    tracing (force traces it again).

    Returns (jobs, notes, unchanged objects, objects with new materials only). Raises InputError
    on bad input."""
    scene = context.scene
    settings = scene.nbf
    objects, hidden = common.split_hidden(context, common.selected_meshes(context))
    size, n = int(settings.texture_size), int(settings.direction_res)
    if n % 4:
        raise InputError(f"direction_res {n} is not a multiple of 4: use {max(4, n - n % 4)} or {n + 4 - n % 4}")
    # the settings keep a value typed past their bounds, to be refused by name here, not clamped
    # without a word (docs/robustness.md)
    limits.check("Texture Size", size, limits.TEXTURE_SIZE)
    limits.check("Direction Resolution", n, limits.DIRECTION_RES, multiple=4)
    for obj in objects:
        common.follow_rename(scene, obj)  # a renamed object's files under its new name: not baked again
    io.remove_stale_temporaries(common.cache_dir(scene))  # those of a writer killed mid-write
    states, occluders = scene_state(context, objects)
    jobs, skipped, rematerialed = [], [], []
    notes = [f"not baked, hidden or disabled for rendering: {', '.join(o.name for o in hidden)}"] if hidden else []
    # the bake reads the viewport's evaluated meshes (Python has no render-evaluated depsgraph)
    differ = [f"'{o.name}': {d}" for o in extract.occluder_sources(scene, context.view_layer,
                                                                 context.evaluated_depsgraph_get())
              for d in extract.render_differences(o)]
    if scene.render.use_simplify and scene.render.simplify_subdivision != scene.render.simplify_subdivision_render:
        differ.insert(0, f"Simplify's Max Subdivision is {scene.render.simplify_subdivision_render} in renders "
                         f"and {scene.render.simplify_subdivision} in the viewport")
    if differ:
        notes.append("baked as the viewport shows it, not as it renders: " + ", ".join(differ[:4])
                     + (f" and {len(differ) - 4} more" if len(differ) > 4 else "")
                     + "; set the viewport's modifiers as the render's to bake what renders")
    for obj, arrays, key in states:
        if not force and unchanged(scene, obj, key):
            skipped.append(obj)
            continue
        samples = rasterize(arrays["uv"], arrays["positions"], arrays["normals"], size)
        if not len(samples.texel_index):
            why = ("its UV faces lie outside the 0-1 UV square" if samples.outside_faces
                   else "all UV faces have zero area")
            raise InputError(f"'{obj.name}' covers no texel of its UV map '{arrays['uv_name']}' ({why}): "
                             "unwrap it again into the 0-1 square")
        if samples.outside_faces:
            notes.append(f"'{obj.name}': {samples.outside_faces} UV faces of '{arrays['uv_name']}' reach outside the "
                         "0-1 UV square (UDIM tiles?): only the square is baked, and the NBF texture repeats over the "
                         "rest; unwrap it into the square")
        if not force and _rematerial(scene, obj, arrays, samples, key, n, notes):
            rematerialed.append(obj)
            continue
        albedo, tint, roughness = _materials(obj, arrays, samples, n, notes)
        if samples.skipped_faces:
            notes.append(f"'{obj.name}': {samples.skipped_faces} zero-area faces skipped")
        job = core_bake.BakeJob(samples, occluders, albedo, n, object_name=obj.name, content_hash=key,
                                glossy_tint=tint, roughness=roughness, visibility_hash=arrays["visibility_hash"],
                                receiver=(arrays["uv"], arrays["positions"]))
        job.uv_name = arrays["uv_name"]
        job.session_uid = obj.session_uid  # which object it is, should the reference die (common.still_there)
        jobs.append((obj, job))
    return jobs, notes, skipped, rematerialed


def finish_jobs(context, jobs, skipped=(), rematerialed=()) -> str:
    """Save each finished bake atomically and link it from the object; returns the summary line.
    An object deleted while it was baked is named, and the others' bakes are still saved."""
    scene = context.scene
    rays = texels = skipped_texels = 0
    seconds = 0.0
    backend = threads = None
    saved, gone = [], []
    for planned, job in jobs:
        obj = common.still_there(planned, job.object_name, getattr(job, "session_uid", None))
        if obj is None:
            gone.append(job.object_name)
            continue
        saved.append((obj, job))
        result = job.result()
        path = common.bake_path(scene, obj)
        result.save(path)
        common.written_whole(path)
        obj.nbf.bake_file = common.stored_path(path)
        obj.nbf.content_hash = result.content_hash
        obj.nbf.uv_map = job.uv_name
        st = result.stats
        rays += st["rays"]
        texels += st["covered_texels"]
        skipped_texels += st["uncovered_texels"]
        seconds += st["step_seconds"]  # traced time: jobs run one after another
        backend, threads = st["backend"], st["threads"]
    jobs = saved
    n = jobs[0][1].n if jobs else 0
    rate = rays / seconds / 1e6 if seconds > 0 else 0.0
    parts = []
    if gone:
        parts.append(f"not saved, deleted during the bake: {', '.join(gone[:4])}{' and more' if len(gone) > 4 else ''}")
    if jobs:
        parts.append(f"Baked {len(jobs)} object(s): {texels} texels x {n * n} directions, {rays / 1e6:.1f} M rays "
                     f"in {seconds:.2f} s ({rate:.1f} M rays/s, {backend}, {threads} threads)")
        parts.append(f"{skipped_texels} uncovered texels skipped")
        if backend == "bvhtree":
            parts.append("traced with Blender's BVHTree on one thread: install embreex in the NBF preferences "
                         "for bakes about 40x faster a core, on every core (docs/benchmarks.md)")
    rematerialed, skipped = common.names_of(rematerialed), common.names_of(skipped)
    if rematerialed:
        parts.append(f"{len(rematerialed)} object(s) with new materials only, their visibility kept (no rays): "
                     f"{', '.join(rematerialed[:4])}")
    if skipped:
        parts.append(f"{len(skipped)} unchanged object(s) not re-baked: {', '.join(skipped[:4])}")
    return "; ".join(parts)


class NBF_OT_bake_transport(common.ModalStart, bpy.types.Operator):
    """Bake per-texel visibility, transport and glossy material data of the selected meshes (Esc cancels)"""

    bl_idname = "nbf.bake_transport"
    bl_label = "Bake Transport"
    bl_options = {'REGISTER', 'UNDO'}
    intact = "earlier bakes are intact"

    # SKIP_SAVE: a button fills the properties it does not set from the last run, so without it one
    # Force Re-bake would make every later plain Bake Transport click re-trace every ray. HIDDEN: not
    # in Adjust Last Operation (F9), whose redo would run the bake blocking (ModalStart.execute)
    force: bpy.props.BoolProperty(name="Force", default=False, options={'SKIP_SAVE', 'HIDDEN'},
                                  description="Bake again even when nothing changed since the last bake")

    @classmethod
    def poll(cls, context):
        from .neural import idle

        return idle(cls, context)

    def _execute(self, context):
        jobs, notes, skipped, rematerialed = prepare_jobs(context, self.force)
        total = sum(j.n_texels for _, j in jobs)
        done = 0
        with common.Progress(context, "Bake Transport") as progress:
            for _, job in jobs:
                job.run(progress=lambda f, job=job, base=done: progress((base + f * job.n_texels) / max(1, total)))
                done += job.n_texels
        return self.done(context, finish_jobs(context, jobs, skipped, rematerialed), notes)

    # ---- modal: one chunk per timer tick, Esc cancels
    def _begin(self, context):
        self._jobs, self._notes, self._skipped, self._rematerialed = prepare_jobs(context, self.force)
        if not self._jobs:  # nothing to trace (unchanged, or new materials only: already written)
            return self.done(context, finish_jobs(context, [], self._skipped, self._rematerialed), self._notes)
        self._index = 0
        self._total = sum(j.n_texels for _, j in self._jobs)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.01, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 1)
        self._hold_scene(context)
        self._busy(context.scene, "Baking transport (Esc to cancel)")
        return {'RUNNING_MODAL'}

    def _end(self, context):
        self._release()  # first: whatever below raises, the run is no longer counted as running
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.scene is not None:  # None: the job's scene was deleted
            context.scene.nbf.busy = ""
            context.scene.nbf.progress = 0.0
        common.redraw(context)

    def _stop(self, context):
        for _, job in self._jobs:
            job.close()
        self._end(context)

    def cancel(self, context):
        """Blender drops the modal (a file load, quit): stop the threads, remove the timer, clear Busy."""
        self._stop(self._release_context(context))

    def modal(self, context, event):
        try:
            context = self._job_context(context)  # the scene it started in, whatever the window shows
            return self._modal(context, event)
        except Exception as e:  # noqa: BLE001 - e.g. the object was deleted mid-bake
            self._stop(self._release_context(context))  # the window's context where the job's scene is gone
            message = str(e) if isinstance(e, InputError) else f"{type(e).__name__}: {e}"
            result = self.failed(context, f"Bake stopped ({message}); earlier bakes are intact")
            common.undo_step("Bake Transport (stopped)")
            return result

    def _modal(self, context, event):
        if event.type == 'Z' and (event.ctrl or event.oskey):
            return {'RUNNING_MODAL'}  # no undo under a running bake: its objects must stay
        if event.type == 'ESC':
            finished = [(o, j) for o, j in self._jobs if j.done]  # the objects already baked keep their bakes
            kept = finish_jobs(context, finished) if finished else ""
            self._stop(context)
            self.report({'WARNING'}, "Bake cancelled; " + (f"kept the finished bakes ({kept})" if kept
                                                           else "earlier bakes are intact"))
            if kept:
                common.undo_step("Bake Transport (cancelled)")  # the kept bakes' links
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        obj, job = self._jobs[self._index]
        job.step()
        if job.done:
            self._index += 1
        done = sum(j.n_texels for _, j in self._jobs[:self._index])
        if self._index < len(self._jobs):
            cur = self._jobs[self._index][1]
            done += cur.cursor
        fraction = done / max(1, self._total)
        context.window_manager.progress_update(fraction)
        context.scene.nbf.progress = fraction
        common.redraw(context)
        if self._index < len(self._jobs):
            return {'RUNNING_MODAL'}
        message = finish_jobs(context, self._jobs, self._skipped, self._rematerialed)
        self._end(context)
        return self.done(context, message, self._notes)


CLASSES = (NBF_OT_bake_transport,)

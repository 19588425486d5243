"""nbf.train, nbf.encode and nbf.bake_neural_basis: the NEURAL path (nbf_addon/neural.py).

- Train fits each baked object's scene model in a worker process (`python -m nbf_addon train
  --json`), never in Blender's UI thread: this module never imports torch. The worker streams JSON
  progress lines and stops, keeping a checkpoint, when its cancel file appears; a later Train
  resumes from that checkpoint. execute() blocks; invoke() runs modal with a progress bar and Esc.
- Encode writes each object's latent texture (numpy only, seconds).
- Bake Neural Basis runs bake -> train -> encode -> shade, skipping every step whose inputs did not
  change (content hashes of the bake, the fit settings and the camera), and writes summary.json
  with what ran, what was skipped and why.

Diffuse texels get a diffuse model (DPI); objects with Glossy BSDF texels also get a glossy model
of the V rho cos rows toward the scene camera (TPI). Objects without glossy texels get no BRDF
slices, no glossy model and no TPI.
"""
from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import sys
import threading
import time

import numpy as np

import bpy

from ..nbf_addon import io, limits, neural
from ..nbf_addon.bake import BakeResult
from ..nbf_addon.errors import Cancelled, InputError
from . import common, extract

ADDON_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # holds nbf_addon/
KINDS = ("diffuse", "glossy")


# ---------------------------------------------------------------- paths and what is up to date
def model_path(scene, obj, kind: str) -> str:
    return os.path.join(common.cache_dir(scene), f"{common.object_stem(obj)}.{kind}.nbfmodel.safetensors")


def latent_path(scene, obj, kind: str) -> str:
    return os.path.join(common.cache_dir(scene), f"{common.object_stem(obj)}.{kind}.latents.exr")


def _model_prop(kind):
    return "model_file" if kind == "diffuse" else "glossy_model_file"


def _latent_prop(kind):
    return "latent_file" if kind == "diffuse" else "glossy_latent_file"


def load_bake(obj) -> tuple[str, BakeResult]:
    from .shade import bake_of

    return bake_of(obj)


def kinds_of(bake) -> list[str]:
    """The models a bake needs: diffuse for albedo texels, glossy for Glossy BSDF texels."""
    return [k for k, need in zip(KINDS, (bake.has_diffuse, bake.has_glossy)) if need]


def fit_config(scene) -> neural.FitConfig:
    # the settings keep a value typed past their bounds, to be refused by name here, not clamped
    # without a word (docs/robustness.md)
    epochs = limits.check("Training Epochs", int(scene.nbf.train_epochs), limits.EPOCHS)
    return neural.FitConfig(epochs=epochs, glossy_core=limits.check("Lobe Core", int(scene.nbf.glossy_core),
                                                                    limits.CORE))


def camera_for(scene, obj, kind):
    from .shade import camera_position

    if kind != "glossy":
        return None
    cam = camera_position(scene)
    if cam is None:
        raise InputError(f"'{obj.name}' has glossy materials: add a scene camera, the highlights are shaded toward it")
    return cam


# ---------------------------------------------------------------- the training worker
def python_executable() -> str:
    """The Python that runs Blender's scripts (Blender's own, or the venv's under the bpy module)."""
    return sys.executable


class Worker:
    """One `python -m nbf_addon train` child process; progress from its JSON lines.

    poll() never blocks: the modal operators call it on every timer tick. request_cancel() writes
    the cancel file, which the worker checks between batches; it then saves a checkpoint at the
    last epoch boundary and exits with 130.
    """

    def __init__(self, bake_path: str, kind: str, camera, out: str, config: neural.FitConfig):
        from dataclasses import asdict

        self.out, self.kind = out, kind
        self.cancel_file = out + ".cancel"
        self.cancel_requested = 0.0
        try:
            os.makedirs(os.path.dirname(out), exist_ok=True)
            if os.path.exists(self.cancel_file):
                os.unlink(self.cancel_file)
        except OSError as e:
            raise InputError(f"cannot write to {os.path.dirname(out)}: {e.strerror or e}") from e
        cmd = [python_executable(), "-m", "nbf_addon", "train", bake_path, "--kind", kind, "--out", out, "--json",
               "--cancel-file", self.cancel_file, "--config", json.dumps(asdict(config))]
        if camera is not None:
            cmd += ["--camera", *map(repr, camera)]
        env = dict(os.environ)
        # the child imports nbf_addon as a top-level package (never this extension's bpy parts),
        # and finds what Blender's Python finds (the extension's site-packages included)
        env["PYTHONPATH"] = os.pathsep.join([ADDON_ROOT] + [p for p in sys.path if p and os.path.isdir(p)])
        try:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                         cwd=ADDON_ROOT)
        except OSError as e:
            raise InputError(f"cannot start the training worker ({python_executable()}): {e.strerror or e}") from e
        self.lines: queue.Queue = queue.Queue()
        self.stderr: list[str] = []
        self.last: dict = {}
        self.seen: list = []  # every JSON line so far
        self._readers = [threading.Thread(target=self._read, args=(self.proc.stdout, True), daemon=True),
                         threading.Thread(target=self._read, args=(self.proc.stderr, False), daemon=True)]
        for t in self._readers:
            t.start()
        _LIVE.add(self)

    def _read(self, stream, is_stdout):
        for line in stream:
            if is_stdout:
                self.lines.put(line)
            else:
                self.stderr.append(line.rstrip("\n"))

    def poll(self) -> float:
        """Read what arrived; the fraction done so far."""
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                break
            try:
                self.last = json.loads(line)
            except ValueError:
                continue
            self.seen.append(self.last)
        return float(self.last.get("fraction", 1.0 if self.last.get("done") or self.last.get("skipped") else 0.0))

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def request_cancel(self) -> None:
        if not self.cancel_requested:
            self.cancel_requested = time.monotonic()
            try:
                with open(self.cancel_file, "w"):
                    pass
            except OSError:  # its folder gone or read-only: it cannot be asked to stop, so it is stopped
                self.proc.kill()

    def kill_if_overdue(self, grace: float = 15.0) -> None:
        """After a cancel request, a worker that has not stopped within `grace` seconds (it checks
        the cancel file between batches only, not while it loads or runs PCA) is killed."""
        if self.cancel_requested and self.running and time.monotonic() - self.cancel_requested > grace:
            self.proc.kill()

    def finished(self) -> dict:
        """The final JSON line of a worker that has exited; raises InputError or Cancelled with its reason."""
        self.proc.wait()
        for t in self._readers:  # every line the worker wrote is read before it is judged
            t.join(timeout=5.0)
        self.poll()
        _LIVE.discard(self)
        if os.path.exists(self.cancel_file):
            os.unlink(self.cancel_file)
        rc = self.proc.returncode
        if rc == 0:
            return self.last
        if rc == 130 or self.cancel_requested:
            raise Cancelled(f"training of the {self.kind} model cancelled; Train resumes from its checkpoint")
        message = next((line for line in reversed(self.stderr) if line.startswith("nbf: ")), None)
        if message:
            raise InputError(message[5:])
        if rc < 0:  # ended by a signal (a SIGKILL from the out-of-memory killer, say): it said nothing
            import signal

            try:
                name = signal.Signals(-rc).name
            except ValueError:
                name = f"signal {-rc}"
            kept = ("its checkpoint is kept: Train resumes from it" if os.path.isfile(self.out + ".checkpoint")
                    else "it had saved no checkpoint yet: Train starts afresh")
            raise InputError(f"the training worker was killed ({name}; the system may have run out of memory) "
                             f"before it finished; {kept}; earlier models are intact")
        tail = self.stderr[-1] if self.stderr else "no message"
        raise InputError(f"the training worker failed (exit {rc}: {tail}); earlier models are intact")

    def result(self, progress=None) -> dict:
        """Block until the end (execute(), batch); Ctrl-C cancels the worker cleanly."""
        try:
            while self.running:
                fraction = self.poll()
                if progress is not None:
                    progress(fraction)
                time.sleep(0.05)
        except KeyboardInterrupt:
            self.cancel()
        return self.finished()

    def cancel(self, timeout: float = 15.0) -> None:
        """Request a cancel and wait for it (killing after `timeout`)."""
        self.request_cancel()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


_LIVE: set = set()  # running workers, stopped when the extension unregisters


def stop_workers() -> None:
    for worker in list(_LIVE):
        if worker.running:
            worker.cancel(timeout=5.0)
        _LIVE.discard(worker)


# ---------------------------------------------------------------- plans
TRAINING_MODULES = ("torch", "safetensors")  # what the training worker imports


def require_training_modules() -> None:
    """InputError naming Install Missing Modules where the training worker could not import what
    it needs: said before a bake or a worker starts, not after minutes of work."""
    from ..panels.preferences import available

    lacking = [m for m in TRAINING_MODULES if not available(m)]
    if lacking:
        raise InputError(f"training needs torch and safetensors ({', '.join(lacking)} missing): Install Missing "
                         "Modules in the NBF preferences (Edit > Preferences > Add-ons > NBF)")


def train_plan(context, objects) -> tuple[list, list[str]]:
    """[(object name, kind, bake path, camera, out, session_uid)] still to fit (names and uids, not
    bpy objects: a long modal run must survive an object being deleted or renamed), and the skipped
    ones with their reason."""
    scene = context.scene
    config = fit_config(scene)
    todo, skipped = [], []
    for obj in objects:
        common.follow_rename(scene, obj)  # a renamed object's model under its new name: not trained again
        path, bake = load_bake(obj)
        for kind in kinds_of(bake):
            camera = camera_for(scene, obj, kind)
            out = model_path(scene, obj, kind)
            if (os.path.isfile(out) and neural.stored_source_key(out) == neural.source_key(bake, kind, camera, config)
                    and common.reads_whole(out, neural.SceneModel.load)):
                setattr(obj.nbf, _model_prop(kind), common.stored_path(out))
                skipped.append(f"{obj.name} {kind} model unchanged")
                continue
            todo.append((obj.name, kind, path, camera, out, obj.session_uid))
        if not bake.has_glossy:
            skipped.append(f"{obj.name}: no glossy texels, so no BRDF slices, no glossy model and no TPI")
    return todo, skipped


def finish_training(scene, name, kind, out, uid=None) -> list[str]:
    """Link the trained model from its object (found by its session_uid where it was renamed
    during the training: the model is then copied under its new name); the warnings about the fit
    (a poor one is said).
    The worker wrote to the cache folder of the time the plan was made: where the file was saved
    to a new folder since (its first save, or Save As, during the training), the model is copied
    into the cache folder it has now, as the save did with the files already there
    (common.adopt_cache), so that the next run finds it and does not train it again."""
    obj = common.find_object(name, uid)
    if obj is None:
        raise InputError(f"'{name}' was deleted during training; its model is at {out}")
    name = obj.name
    here = model_path(scene, obj, kind)
    if os.path.normpath(here) != os.path.normpath(out):
        try:
            os.makedirs(os.path.dirname(here), exist_ok=True)
            with io.atomic_path(here) as tmp:
                shutil.copy2(out, tmp)
        except OSError as e:
            raise InputError(f"cannot copy {name}'s {kind} model into {os.path.dirname(here)}: "
                             f"{e.strerror or e}; it is at {out}") from e
        out = here
    setattr(obj.nbf, _model_prop(kind), common.stored_path(out))
    info = neural.stored_info(out)
    return [w for w in (neural.checkpoint_note(info, name, kind), neural.fit_warning(info, name, kind)) if w]


def encode_objects(context, objects) -> tuple[list[str], list[str]]:
    """Write every object's latent textures; (done, skipped) descriptions."""
    scene = context.scene
    done, skipped = [], []
    for obj in objects:
        common.follow_rename(scene, obj)
        _, bake = load_bake(obj)
        for kind in kinds_of(bake):
            path = common.resolve(getattr(obj.nbf, _model_prop(kind)))
            if not path or not os.path.isfile(path):
                raise InputError(f"'{obj.name}' has no {kind} model: run Train (nbf.train) first")
            model = neural.SceneModel.load(path)
            # glossy latents are encoded toward the camera the model was trained toward, which the
            # model's key holds: a camera moved since (during a Bake Neural Basis's training, say)
            # leaves the model and its latents valid, and Shade re-encodes toward the new view
            trained = model.info.get("camera") if kind == "glossy" else None
            camera = tuple(trained) if trained is not None else camera_for(scene, obj, kind)
            expected = neural.source_key(bake, kind, camera, neural.FitConfig(**_config_dict(model)))
            if model.source_hash != expected:
                raise InputError(f"'{obj.name}': its {kind} model was trained on another bake: run Train again")
            out = latent_path(scene, obj, kind)
            target = GlossyTexels(bake) if kind == "glossy" else bake
            if (os.path.isfile(out) and neural.stored_latent_key(out) == (model.hash, model.source_hash)
                    and common.reads_whole(out, lambda p: neural.read_latents(p, target, model))):
                setattr(obj.nbf, _latent_prop(kind), common.stored_path(out))
                skipped.append(f"{obj.name} {kind} latents unchanged")
                continue
            latents = neural.encode_source(neural.transport_source(bake, kind, camera), model)
            neural.write_latents(out, target, latents, model)
            common.written_whole(out)
            setattr(obj.nbf, _latent_prop(kind), common.stored_path(out))
            done.append(f"{obj.name} {kind}")
    return done, skipped


def _config_dict(model) -> dict:
    cfg = dict(model.info.get("config", {}))
    if "betas" in cfg:
        cfg["betas"] = tuple(cfg["betas"])
    return cfg


class GlossyTexels:
    """The glossy texels of a bake (GlossyReferenceShader.active), shaped like a bake for the
    latent texture's layout."""

    def __init__(self, bake):
        self.texture_size, self.object_name = bake.texture_size, bake.object_name
        self.texel_index = bake.texel_index[np.nonzero(np.any(bake.glossy_tint > 0, axis=1))[0]]


def write_summary(scene, summary: dict) -> str:
    path = os.path.join(common.cache_dir(scene), "summary.json")
    io.atomic_write_json(path, summary)
    return path


# ---------------------------------------------------------------- operators
def idle(cls, context) -> bool:
    """poll(): one long NBF job at a time (a second Train or Bake under a running one would write
    the same files)."""
    if context.scene is None:
        return False
    if context.scene.nbf.busy:
        cls.poll_message_set(f"NBF is busy: {context.scene.nbf.busy}")
        return False
    for job in list(common.RUNNING):  # a job of another scene: the two would share cache files
        scene = next((s for s in bpy.data.scenes if s.as_pointer() == job._scene_pointer), None)
        where = f" in scene '{scene.name}'" if scene is not None else ""
        what = scene.nbf.busy if scene is not None else getattr(job, "busy_note", "a job runs")
        cls.poll_message_set(f"NBF is busy{where}: {what}")
        return False
    return True


class _Modal(common.ModalStart):
    """Shared modal plumbing: a timer, the progress bar, Esc and no undo while running."""

    _timer = None
    _worker = None

    def _start(self, context, label):
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 1)
        self._hold_scene(context)
        self._busy(context.scene, f"{label} (Esc to cancel)")
        return {'RUNNING_MODAL'}

    def _end(self, context):
        self._release()  # first: whatever below raises, the run is no longer counted as running
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        if self._worker is not None and self._worker.running:
            self._worker.cancel(timeout=5.0)
        self._worker = None
        wm.progress_end()
        if context.scene is not None:  # None: the job's scene was deleted
            context.scene.nbf.busy = ""
            context.scene.nbf.progress = 0.0
        common.redraw(context)

    def _stop(self, context):
        """Everything a stopped run must release (the timer, the worker; subclasses add theirs)."""
        self._end(context)

    def cancel(self, context):
        """Blender drops the modal (a file load, quit): stop the worker, remove the timer."""
        self._stop(self._release_context(context))

    def modal(self, context, event):
        if event.type == 'Z' and (event.ctrl or event.oskey):
            return {'RUNNING_MODAL'}  # no undo under a running job: its objects must stay
        try:
            context = self._job_context(context)  # the scene it started in, whatever the window shows
            return self._modal(context, event)
        except InputError as e:
            self._stop(self._release_context(context))  # the window's context where the job's scene is gone
            result = self.failed(context, str(e))
        except Cancelled as e:
            self._stop(context)
            self.report({'WARNING'}, str(e))
            context.scene.nbf.last_notes = str(e)
            result = {'CANCELLED'}
        except Exception as e:  # noqa: BLE001 - the timer, bake threads and the worker never stay behind
            self._stop(context)
            result = self.failed(context, f"stopped ({type(e).__name__}: {e}); earlier results are intact")
        common.undo_step(f"{self.bl_label} (stopped)")  # what it kept before it stopped
        return result

    def _cancelling(self, context, event):
        """Esc was pressed: while the worker is still stopping, the modal result for `event` (the
        UI stays responsive: only the timer's ticks and a second Esc are the job's, every other
        event passes through, for the up to 15 s the worker may take to stop); None once it is
        gone."""
        self._worker.kill_if_overdue()
        if self._worker.running:
            self._busy(context.scene, "Cancelling: the worker saves a checkpoint")
            common.redraw(context)
            return {'RUNNING_MODAL'} if event.type in ('TIMER', 'ESC') else {'PASS_THROUGH'}
        return None

    def _progress(self, context, fraction):
        context.window_manager.progress_update(fraction)
        context.scene.nbf.progress = fraction
        common.redraw(context)


def _run_training(context, todo, progress=None, notes=None) -> list[str]:
    """Train each of `todo` in turn, blocking; the done descriptions (warnings go to `notes`)."""
    config = fit_config(context.scene)
    done = []
    for i, (name, kind, path, camera, out, uid) in enumerate(todo):
        worker = Worker(path, kind, camera, out, config)
        final = worker.result(progress=None if progress is None else
                              (lambda f, i=i: progress((i + f) / max(1, len(todo)))))
        warnings = finish_training(context.scene, name, kind, out, uid)
        if notes is not None:
            notes += warnings
        done.append(f"{name} {kind} in {final.get('seconds', 0):.0f} s")
    return done


class NBF_OT_train(_Modal, bpy.types.Operator):
    """Fit the neural scene model of each selected baked mesh in a worker process (Esc cancels; Train resumes)"""

    bl_idname = "nbf.train"
    bl_label = "Train"
    bl_options = {'REGISTER', 'UNDO'}
    intact = "earlier models are intact"

    @classmethod
    def poll(cls, context):
        return idle(cls, context)

    def _execute(self, context):
        todo, skipped = train_plan(context, common.selected_meshes(context))
        if todo:
            require_training_modules()
        t0 = time.perf_counter()
        notes = []
        with common.Progress(context, "Train") as progress:
            done = _run_training(context, todo, progress=progress, notes=notes)
        return self.done(context, _message("Trained", done, skipped, time.perf_counter() - t0), notes)

    def _begin(self, context):
        """The modal run's start: plan, then the timer (modal() does the rest, one tick at a time)."""
        self._todo, self._skipped = train_plan(context, common.selected_meshes(context))
        if not self._todo:
            return self.execute(context)
        require_training_modules()
        self._index, self._worker, self._done, self._t0 = 0, None, [], time.perf_counter()
        self._notes = []
        return self._start(context, "Training")

    def _modal(self, context, event):
        if event.type == 'ESC' and self._worker is not None:
            self._worker.request_cancel()
        if self._worker is not None and self._worker.cancel_requested:
            waiting = self._cancelling(context, event)
            if waiting is not None:
                return waiting
            self._worker = None
            raise Cancelled("Train cancelled; the next Train resumes from the checkpoint")
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        name, kind, path, camera, out, uid = self._todo[self._index]
        if self._worker is None:
            self._worker = Worker(path, kind, camera, out, fit_config(context.scene))
        fraction = self._worker.poll()
        self._progress(context, (self._index + fraction) / len(self._todo))
        if self._worker.running:
            return {'RUNNING_MODAL'}
        final = self._worker.finished()
        self._notes += finish_training(context.scene, name, kind, out, uid)
        self._done.append(f"{name} {kind} in {final.get('seconds', 0):.0f} s")
        self._index, self._worker = self._index + 1, None
        if self._index < len(self._todo):
            return {'RUNNING_MODAL'}
        self._end(context)
        return self.done(context, _message("Trained", self._done, self._skipped, time.perf_counter() - self._t0),
                         self._notes)


def _message(verb, done, skipped, seconds) -> str:
    parts = [f"{verb} {len(done)}: {', '.join(done)}" if done else f"{verb} nothing"]
    if skipped:
        parts.append("skipped: " + ", ".join(skipped))
    parts.append(f"{seconds:.1f} s")
    return "; ".join(parts)


class NBF_OT_encode(common.Reported, bpy.types.Operator):
    """Write the latent textures (3x8x8 floats a texel, OpenEXR) of each selected trained mesh"""

    bl_idname = "nbf.encode"
    bl_label = "Encode"
    bl_options = {'REGISTER', 'UNDO'}
    intact = "earlier latents are intact"

    @classmethod
    def poll(cls, context):
        return idle(cls, context)

    def _execute(self, context):
        t0 = time.perf_counter()
        done, skipped = encode_objects(context, common.selected_meshes(context))
        return self.done(context, _message("Encoded", done, skipped, time.perf_counter() - t0))


class NBF_OT_bake_neural_basis(_Modal, bpy.types.Operator):
    """Bake, train, encode and shade (NEURAL) the selected meshes in one click; unchanged steps are skipped (Esc cancels)"""

    bl_idname = "nbf.bake_neural_basis"
    bl_label = "Bake Neural Basis"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return idle(cls, context)

    # -- the steps, shared by execute() and modal()
    def _setup(self, context):
        from .bake_transport import prepare_jobs

        if context.scene.nbf.env_image is None:  # before minutes of work, not after
            raise InputError("no environment image: pick one in the NBF panel (scene.nbf.env_image)")
        extract.require_pixels(context.scene.nbf.env_image)  # and one that can be read (its file there)
        self._t0 = time.perf_counter()
        self._timings = {}
        objects, hidden = common.split_hidden(context, common.selected_meshes(context))
        self._names, self._hidden = [o.name for o in objects], [o.name for o in hidden]
        # followed through the bake (_follow_objects)
        self._planned = [(o, o.name, o.session_uid) for o in objects]
        self._uids = {o.name: o.session_uid for o in objects}
        # whether anything needs training is known only after the bake: no bake (nor the
        # materials-only rewrite of a bake file) where the training worker could not start
        require_training_modules()
        self._jobs, self._notes, self._bake_skipped, self._rematerialed = prepare_jobs(context)
        if context.scene.camera is None:  # glossy texels are trained toward it: say so before the bake
            pending = {o.name for o, _ in self._jobs}
            glossy = [o.name for o, job in self._jobs if job.glossy_tint is not None and np.any(job.glossy_tint > 0)]
            glossy += [o.name for o in objects if o.name not in pending and o.nbf.bake_file and load_bake(o)[1].has_glossy]
            if glossy:
                for _, job in self._jobs:
                    job.close()
                raise InputError(f"'{glossy[0]}' has glossy materials: add a scene camera, the highlights are "
                                 "shaded toward it")
        self._bake_index = 0
        self._baked, self._todo, self._trained = [], [], []

    def _objects(self) -> list:
        """The objects, followed by session_uid through a rename: one deleted during a long run is a
        clear error, not a crash."""
        found = [(n, common.find_object(n, self._uids.get(n))) for n in self._names]
        missing = [n for n, obj in found if obj is None]
        if missing:
            raise InputError(f"{', '.join(missing)} was deleted during Bake Neural Basis: run it again")
        self._names = [obj.name for _, obj in found]  # renamed ones under their new names
        self._uids = {obj.name: obj.session_uid for _, obj in found}
        return [obj for _, obj in found]

    def _save_bakes(self, context, jobs):
        from .bake_transport import finish_jobs

        self._bake_message = finish_jobs(context, jobs, self._bake_skipped, self._rematerialed)
        self._baked = [obj.name for obj in (common.still_there(o, j.object_name, j.session_uid) for o, j in jobs)
                       if obj is not None]

    def _follow_objects(self) -> None:
        """After the bake: an object deleted meanwhile is left out of the training, with a note (its
        bake was not saved), and one renamed is followed. Later, a deleted object stops the run
        (`_objects`)."""
        names, gone = [], []
        for obj, name, uid in self._planned:
            obj = common.still_there(obj, name, uid)
            (gone.append(name) if obj is None else names.append(obj.name))
            if obj is not None:
                self._uids[obj.name] = obj.session_uid
        if not names:
            raise InputError(f"{', '.join(gone)} was deleted during the bake: nothing left to train")
        if gone:
            self._notes.append(f"left out, deleted during the bake: {', '.join(gone)}")
        self._names = names

    def _after_bake(self, context):
        self._save_bakes(context, self._jobs)
        self._follow_objects()
        self._timings["bake"] = round(time.perf_counter() - self._t0, 3)
        self._t1 = time.perf_counter()
        self._todo, self._train_skipped = train_plan(context, self._objects())
        self._train_index, self._worker = 0, None

    def _finish(self, context) -> str:
        from .shade import shade_objects

        objects = self._objects()
        self._timings["train"] = round(time.perf_counter() - self._t1, 2)
        t2 = time.perf_counter()
        encoded, encode_skipped = encode_objects(context, objects)
        self._timings["encode"] = round(time.perf_counter() - t2, 3)
        t3 = time.perf_counter()
        scene = context.scene
        if scene.nbf.method != 'NEURAL':  # the scene's setting: said, with the objects it leaves behind
            from .live import shaded_objects

            was = scene.nbf.bl_rna.properties["method"].enum_items[scene.nbf.method].name
            others = [o.name for o in shaded_objects(scene)
                      if o not in objects and not (o.nbf.model_file or o.nbf.glossy_model_file)]
            scene.nbf.method = 'NEURAL'
            note = f"the scene's Method is now Neural (was {was})"
            if others:
                note += (f", and {', '.join(repr(n) for n in others[:3])}{' and more' if len(others) > 3 else ''}, "
                         "shaded before, keep their textures until Bake Neural Basis runs on them")
            self._notes.append(note)
        shade_message, notes = shade_objects(context, objects)
        self._notes += notes
        self._timings["shade"] = round(time.perf_counter() - t3, 3)
        self._timings["total"] = round(time.perf_counter() - self._t0, 2)
        bakes = [load_bake(o)[1] for o in objects]
        summary = {
            "objects": self._names, "method": "NEURAL",
            "texture_size": int(scene.nbf.texture_size), "direction_res": int(scene.nbf.direction_res),
            "sun_core": int(scene.nbf.sun_core), "sun_visibility": scene.nbf.sun_visibility,
            "light_rotation": scene.nbf.light_rotation,
            "steps": {
                "bake": {"baked": self._baked, "unchanged": common.names_of(self._bake_skipped),
                         "new_materials_only": common.names_of(self._rematerialed)},
                "train": {"trained": self._trained, "skipped": self._train_skipped},
                "encode": {"encoded": encoded, "skipped": encode_skipped},
                "shade": shade_message,
            },
            "skipped": {
                "uncovered_texels": int(sum(b.texture_size ** 2 - b.n_texels for b in bakes)),
                "no_tpi": [o.name for o, b in zip(objects, bakes) if not b.has_glossy],
                "no_dpi": [o.name for o, b in zip(objects, bakes) if not b.has_diffuse],
                "not_baked_hidden_or_render_disabled": self._hidden,
            },
            "timings_s": self._timings,
            "notes": self._notes,
        }
        path = write_summary(scene, summary)
        nothing = not self._baked and not self._trained and not encoded and not self._rematerialed
        head = "Nothing changed: re-baked, re-trained and re-encoded nothing" if nothing else \
            f"Bake Neural Basis: baked {len(self._baked)}, trained {len(self._trained)}, encoded {len(encoded)}"
        if self._rematerialed:
            head += f", new materials only (visibility kept) {len(self._rematerialed)}"
        return f"{head}; {shade_message}; {self._timings['total']:.1f} s in all; summary: {path}"

    def _execute(self, context):
        self._setup(context)
        with common.Progress(context, "Bake Neural Basis") as progress:
            total, done = sum(j.n_texels for _, j in self._jobs) or 1, 0
            for _, job in self._jobs:  # the bar runs over all objects' texels, not again for each
                job.run(progress=lambda f, base=done, job=job: progress(0.2 * (base + f * job.n_texels) / total))
                done += job.n_texels
            self._after_bake(context)
            self._trained = _run_training(context, self._todo, progress=lambda f: progress(0.2 + 0.7 * f),
                                          notes=self._notes)
            message = self._finish(context)
        return self.done(context, message, self._notes)

    def _begin(self, context):
        self._setup(context)
        self._stage = "bake"
        return self._start(context, "Bake Neural Basis")

    def _stop(self, context):
        for _, job in self._jobs:
            job.close()
        self._end(context)

    def _modal(self, context, event):
        cancelled = "Bake Neural Basis cancelled; finished steps are kept and the next run resumes"
        if event.type == 'ESC':
            if self._stage == "bake":  # the objects already baked keep their bakes
                self._save_bakes(context, [(o, j) for o, j in self._jobs if j.done])
                raise Cancelled(cancelled)
            if self._worker is None:
                raise Cancelled(cancelled)
            self._worker.request_cancel()
        if self._worker is not None and self._worker.cancel_requested:
            waiting = self._cancelling(context, event)
            if waiting is not None:
                return waiting
            self._worker = None
            raise Cancelled(cancelled)
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        if self._stage == "bake":
            if self._bake_index < len(self._jobs):
                job = self._jobs[self._bake_index][1]
                job.step()
                self._progress(context, 0.2 * (self._bake_index + job.progress) / max(1, len(self._jobs)))
                if job.done:
                    self._bake_index += 1
                return {'RUNNING_MODAL'}
            self._after_bake(context)
            self._stage = "train"
        if self._stage == "train":
            if self._train_index < len(self._todo):
                name, kind, path, camera, out, uid = self._todo[self._train_index]
                if self._worker is None:
                    self._worker = Worker(path, kind, camera, out, fit_config(context.scene))
                fraction = self._worker.poll()
                self._progress(context, 0.2 + 0.7 * (self._train_index + fraction) / len(self._todo))
                if self._worker.running:
                    return {'RUNNING_MODAL'}
                final = self._worker.finished()
                self._notes += finish_training(context.scene, name, kind, out, uid)
                self._trained.append(f"{name} {kind} in {final.get('seconds', 0):.0f} s")
                self._train_index, self._worker = self._train_index + 1, None
                return {'RUNNING_MODAL'}
            self._stage = "finish"
            self._progress(context, 0.95)
            return {'RUNNING_MODAL'}
        message = self._finish(context)
        self._end(context)
        return self.done(context, message, self._notes)


CLASSES = (NBF_OT_train, NBF_OT_encode, NBF_OT_bake_neural_basis)

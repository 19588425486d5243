"""Shared pieces of the operators: selection, cache paths, result images and material wiring."""
from __future__ import annotations

import os
import re
import shutil
import tempfile

import numpy as np

import bpy

from ..nbf_addon import io
from ..nbf_addon.errors import Cancelled, InputError
from .extract import NBF_OUTPUT, render_collections, renders, shows_itself


class Reported:
    """Operator mixin: execute() runs _execute() and turns every error into one report line
    (InputError and Cancelled as they read, anything else with its type and what is kept, never
    a traceback); done() reports the warnings and the result line."""

    intact = "earlier results are intact"

    def execute(self, context):
        return self.guarded(self._execute, context)

    def guarded(self, step, context):
        try:
            return step(context)
        except (InputError, Cancelled) as e:
            return self.failed(context, str(e))
        except Exception as e:  # noqa: BLE001 - one line for the user, never a traceback
            return self.failed(context, f"{self.bl_label} failed ({type(e).__name__}: {e}); {self.intact}")

    def failed(self, context, message):
        """An ERROR report, kept in the panel (scene.nbf.last_notes) after the status bar clears."""
        self.report({'ERROR'}, message)
        _keep_notes(context, [f"{self.bl_label}: {message}"])
        return {'CANCELLED'}

    def done(self, context, message, notes=()):
        for note in notes:
            self.report({'WARNING'}, note)
        context.scene.nbf.last_report = message
        _keep_notes(context, notes)
        self.report({'INFO'}, message)
        return {'FINISHED'}


def _keep_notes(context, notes):
    scene = getattr(context, "scene", None)
    if scene is not None and hasattr(scene, "nbf"):
        scene.nbf.last_notes = "; ".join(notes)


def still_there(obj, name: str, uid: int | None):
    """The object a job was planned for, or None where it is gone: a reference held across a long
    modal run dies when the object is deleted, or when an undo step (Edit > Undo, which a running
    job lets through) reloads the data. Then the object of that name, if it is the same object
    (its session_uid, which an undo keeps): one added since under a deleted object's free name is
    another object, and must not take its bake."""
    try:
        obj.name  # noqa: B018 - raises ReferenceError for a removed object
        return obj
    except ReferenceError:
        found = bpy.data.objects.get(name)
        return found if found is not None and uid is not None and found.session_uid == uid else None


def find_object(name: str, uid: int | None):
    """The object a job planned under `name`, by its session_uid: the object of that name where it
    is that object, else the same object under a new name (renamed meanwhile); None where it is
    gone, also where another object took the name. Without a uid, the object of that name."""
    obj = bpy.data.objects.get(name)
    if obj is not None and (uid is None or obj.session_uid == uid):
        return obj
    if uid is None:
        return None
    return next((o for o in bpy.data.objects if o.session_uid == uid), None)


def names_of(objects) -> list[str]:
    """The names of the objects still there (others were deleted during the run)."""
    names = []
    for obj in objects:
        try:
            names.append(obj.name)
        except ReferenceError:
            pass
    return names


def undo_step(message: str) -> None:
    """An undo step for what a modal run kept although it ended cancelled or failed: Blender pushes
    none for a run that returns CANCELLED, yet its finished bakes, trained models and notes are
    written, and without a step of their own the next Ctrl+Z would go back past them and drop
    those links silently (the next run would then bake and train them again)."""
    try:
        bpy.ops.ed.undo_push(message=message)
    except RuntimeError:  # no undo stack here: nothing to push onto
        pass


class ModalStart(Reported):
    """Reported, and invoke(): execute() where no window can run a modal operator (background
    mode, where timers never fire), else _begin(), which starts the modal run.

    A modal run works for the scene it started in (`_hold_scene`, `_job_context`): a scene switch
    in the top bar passes through a running job, and the window's scene is then another one."""

    _scene_pointer = None

    def execute(self, context):
        # Repeat Last (Shift+R) and a redo from Adjust Last Operation (F9) call execute(), which
        # bakes or trains blocking the UI thread for minutes, with no progress bar and no Esc: they
        # are refused, and the buttons (or F3) run the job modal. (Their operators keep REGISTER:
        # without it F9 would adjust the operator before them, undoing past the job's step.)
        options = getattr(self, "options", None)
        if getattr(options, "is_repeat_last", False) or getattr(options, "is_repeat", False):
            return self.failed(context, f"{self.bl_label} is not repeated from Repeat Last or Adjust Last "
                                        "Operation, which would run it blocking, with no progress bar and no "
                                        "Esc: click its button (or find it with F3)")
        return super().execute(context)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        return self.guarded(self._begin, context)

    def _hold_scene(self, context):
        """At the start of a modal run: its scene and view layer, and its window manager for
        `stop_running_jobs`."""
        self._scene_pointer = context.scene.as_pointer()
        layer = getattr(context, "view_layer", None)
        self._view_layer_name = None if layer is None else layer.name
        self._wm = context.window_manager
        RUNNING.add(self)

    def _release(self):
        """At the end of a modal run."""
        RUNNING.discard(self)

    def _busy(self, scene, text: str) -> None:
        """The panel's Busy line for this run; kept, so that an undo under it can put it back."""
        self.busy_note = text
        scene.nbf.busy = text

    def _job_context(self, context):
        """`context`, with the scene the run started in as its scene; InputError if that scene
        was deleted meanwhile."""
        pointer = self._scene_pointer
        if pointer is None:
            return context
        layer = getattr(context, "view_layer", None)
        if (context.scene is not None and context.scene.as_pointer() == pointer
                and (layer is None or layer.name == self._view_layer_name)):
            return context
        scene = next((s for s in bpy.data.scenes if s.as_pointer() == pointer), None)
        if scene is None:
            raise InputError("the scene this job started in was deleted")
        return _SceneContext(context, scene, self._view_layer_name)

    def _release_context(self, context):
        """The context a stopping run releases its scene in: its own, or where that was deleted,
        one without a scene (the window's scene is not the job's to release)."""
        try:
            return self._job_context(context)
        except InputError:
            return _SceneContext(context, None)


class Progress:
    """The window manager's progress bar, for an operator's execute(); in background mode (`blender
    -b`, the bpy module), where Blender shows no bar, also a line on stdout at each tenth of the
    work, so that a batch bake shows where it is."""

    def __init__(self, context, label: str):
        self._wm, self._label, self._tenth = context.window_manager, label, 0
        self._text = bool(bpy.app.background)

    def __enter__(self):
        self._wm.progress_begin(0, 1)
        return self

    def __exit__(self, *exc):
        self._wm.progress_end()
        return False

    def __call__(self, fraction: float) -> None:
        self._wm.progress_update(fraction)
        tenth = int(min(max(fraction, 0.0), 1.0) * 10)
        if self._text and tenth > self._tenth:
            self._tenth = tenth
            print(f"NBF: {self._label}: {10 * tenth}%", flush=True)


# the modal NBF jobs running now. Blender frees a modal operator whose class is unregistered
# without calling its cancel() (an extension disabled, scripts reloaded), so unregister() stops
# them here: their timers, progress bars, workers and Busy text must not stay behind
RUNNING: set = set()


def stop_running_jobs() -> None:
    import types

    try:
        for op in list(RUNNING):
            try:  # an operator Blender already freed raises ReferenceError here
                scene = next((s for s in bpy.data.scenes if s.as_pointer() == op._scene_pointer), None)
                op._stop(types.SimpleNamespace(window_manager=op._wm, screen=None, window=None, scene=scene))
            except Exception as e:  # noqa: BLE001 - an unregister must finish; the rest still goes
                print(f"NBF: could not stop a running job: {type(e).__name__}: {e}")
    finally:
        RUNNING.clear()
    for scene in getattr(bpy.data, "scenes", ()):  # no scene left busy by a job that is gone
        settings = getattr(scene, "nbf", None)
        if settings is not None and (settings.busy or settings.progress):
            settings.busy = ""
            settings.progress = 0.0


def restore_running_busy() -> None:
    """After an undo or redo the settings are the undo step's, the Busy line among them: that of
    before a running job (Edit > Undo from the menu passes through a job; its Ctrl+Z does not), or
    that of a job that ended since (a step pushed while it ran). Each scene shows its running job's
    line again, or none: a stale one would refuse every NBF job until the file is reloaded."""
    notes = {}
    for op in list(RUNNING):
        try:
            notes[op._scene_pointer] = getattr(op, "busy_note", "") or "a job runs"
        except ReferenceError:  # an operator Blender already freed
            continue
    for scene in bpy.data.scenes:
        settings = getattr(scene, "nbf", None)
        if settings is None:
            continue
        note = notes.get(scene.as_pointer(), "")
        if settings.busy != note:
            settings.busy = note
        if not note and settings.progress:
            settings.progress = 0.0


class _SceneContext:
    """A context whose scene (None: deleted) and view layer are a job's own, everything else the
    context's: the objects' visibility and evaluated meshes are read in the job's view layer."""

    def __init__(self, context, scene, view_layer_name=None):
        self._context, self.scene = context, scene
        self.view_layer = None
        if scene is not None:
            self.view_layer = scene.view_layers.get(view_layer_name or "") or scene.view_layers[0]

    def evaluated_depsgraph_get(self):
        self.view_layer.update()
        return self.view_layer.depsgraph

    def __getattr__(self, name):
        return getattr(self._context, name)


def selected_meshes(context) -> list:
    """The selected mesh objects; an error names what was selected when none is a mesh."""
    selected = list(context.selected_objects)
    meshes = [o for o in selected if o.type == 'MESH']
    if not meshes:
        if selected:
            kinds = ", ".join(f"'{o.name}' ({o.type.lower()})" for o in selected[:3])
            raise InputError(f"no mesh selected ({kinds}): select the mesh objects to bake")
        raise InputError("nothing selected: select the mesh objects to bake")
    for o in meshes:
        # a linked object's settings and material are the library's: nothing here would be saved
        if o.library is not None or o.override_library is not None:
            what = "linked from a library" if o.library is not None else "a library override"
            raise InputError(f"'{o.name}' is {what}: its bake, material and settings would not be saved here; "
                             "make it local (Object > Relations > Make Local), or bake it in its own file")
        # in Edit Mode the evaluated mesh leaves out the modifiers hidden there: not what renders
        hidden = [m.name for m in o.modifiers if m.show_viewport and not m.show_in_editmode]
        if o.mode == 'EDIT' and hidden:
            raise InputError(f"'{o.name}' is in Edit Mode, where its modifiers {', '.join(hidden[:3])} are off: "
                             "Tab back to Object Mode to bake what renders")
    return meshes


def split_hidden(context, objects) -> tuple[list, list]:
    """(bakeable, hidden): objects hidden in the view layer or disabled for rendering (themselves,
    through their collections, or as an instancer hidden from renders) are not baked."""
    keep, hidden = [], []
    collections = render_collections(context.scene)
    for o in objects:
        (keep if renders(o, context.view_layer, collections) and shows_itself(o) else hidden).append(o)
    if objects and not keep:
        raise InputError(f"every selected mesh is hidden or disabled for rendering ({', '.join(o.name for o in hidden[:3])}): "
                         "show them or enable them for rendering")
    return keep, hidden


def cache_dir(scene) -> str:
    """Absolute cache folder: scene.nbf.cache_dir, '//' beside the .blend or, for an unsaved file,
    in this session's temporary folder (session_folder)."""
    raw = scene.nbf.cache_dir or "//nbf_cache/"
    if raw.startswith("//") and not bpy.data.filepath:
        return os.path.join(session_folder(), raw[2:])
    return os.path.abspath(bpy.path.abspath(raw))


_SESSION: list = []  # this Blender's temporary folder, made up at its first use


def session_folder() -> str:
    """The temporary folder of this Blender session's unsaved files:
    <temp>/nbf_cache/session-<process id>-<random>. Two Blenders with unsaved files once shared
    one folder, whose files are named by object only, so one session shaded the other's bake
    (docs/robustness.md). It is removed when the session ends, or where that did not happen (a
    crash, a kill) at the next start (remove_ended_sessions); the first save copies what it
    holds beside the .blend (adopt_cache)."""
    if not _SESSION:
        import atexit
        import secrets

        _SESSION.append(os.path.join(tempfile.gettempdir(), "nbf_cache",
                                     f"session-{os.getpid()}-{secrets.token_hex(4)}"))
        atexit.register(_remove_session, _SESSION[0])
    return _SESSION[0]


def _remove_session(folder: str) -> None:
    shutil.rmtree(folder, ignore_errors=True)


def remove_ended_sessions() -> int:
    """Remove the temporary folders of the sessions whose process is gone (at register: the next
    start after a crash or a kill). A folder whose process may still run is kept. Returns the
    number removed. They are looked for beside this session's own folder: the temporary folder
    Python names can change within a session (TMPDIR set after the first call)."""
    root = os.path.dirname(session_folder())
    try:
        names = os.listdir(root)
    except OSError:
        return 0
    removed = 0
    for name in names:
        match = re.fullmatch(r"session-(\d+)-[0-9a-f]+", name)
        if match and not io.process_alive(int(match.group(1))):
            shutil.rmtree(os.path.join(root, name), ignore_errors=True)
            removed += 1
    return removed


_WHOLE: dict = {}  # path -> (mtime_ns, size, inode) of a cache file seen to read whole


def reads_whole(path: str, read) -> bool:
    """Whether the file at `path` reads whole: read(path) raises no InputError, so a bake's every
    array matches its checksum (an .npz stores a CRC-32 of each), a model's weights their stored
    hash, a latent texture decodes. The skip tests of Bake Transport, Train and Encode ask this as
    well as the header's key: a file damaged inside, its header intact, failed to load with `bake
    again` (`train again`, `encode again`), yet those steps skipped it as unchanged, so the step
    the error named never repaired it (docs/robustness.md). A file seen whole is not read again
    until it changes (its modification time, size or inode), so an unchanged step stays cheap."""
    try:
        st = os.stat(path)
    except OSError:
        return False
    key = (st.st_mtime_ns, st.st_size, st.st_ino)
    if _WHOLE.get(path) == key:
        return True
    try:
        read(path)
    except InputError:
        return False
    _WHOLE[path] = key
    return True


def written_whole(path: str) -> None:
    """A file just written whole (renamed into place after its write finished): reads_whole need
    not read it back."""
    try:
        st = os.stat(path)
    except OSError:
        return
    _WHOLE[path] = (st.st_mtime_ns, st.st_size, st.st_ino)


def foreign_bake(obj, bake) -> str | None:
    """The error for a bake file that holds another bake than the one obj's link was made for (an
    undone re-bake restores the link and its hash, not the file), or None. Shade and the live pass
    refuse such a file alike: shading it would put another geometry, at its own size, into the
    object's texture (docs/robustness.md)."""
    if bake.content_hash and obj.nbf.content_hash and bake.content_hash != obj.nbf.content_hash:
        return (f"'{obj.name}': its bake file belongs to another bake (it was baked again since the link "
                "was made): run Bake Transport (nbf.bake_transport) again")
    return None


FILE_PROPS = ("bake_file", "model_file", "latent_file", "glossy_model_file", "glossy_latent_file")


_ADOPTED: list = []  # (object name, property, value before) of the save in progress
_PENDING: dict = {}  # destination -> its copy, written beside it: put in place once the save succeeds


def adopt_cache(filepath: str) -> int:
    """A save to a new folder (save_pre, with the new path): the first save of an unsaved file, or
    Save As elsewhere. A '//' cache then means another folder, so the NBF files of the objects are
    copied from the cache they are in (the temporary one of an unsaved file) into the cache beside
    the new .blend, and the objects point there, so the saved file holds those links: nothing is
    baked or trained again after the save. Copies, not moves: the old .blend still uses its own,
    and a Save Copy leaves the session where it was.

    Each copy is written to a temporary file beside its destination and put in place only once
    the save succeeded (adoption_done); a failed save (a full disk, save_post_fail) removes them
    and gives the objects their links back (adoption_failed), so it changes nothing (before, the
    objects were left linked to files that were never written beside a file that was never saved,
    and the next Shade said `no bake`; docs/robustness.md). A copy that fails is removed at once,
    and its object keeps its link. A save that leaves the session where it was (Save Copy, an
    autosave) gets the old paths back in `adoption_done`; the copy keeps its files. Returns the
    number of files copied; raises OSError, once the others are copied, for the first that
    failed."""
    _ADOPTED.clear()
    _discard_pending()
    if not filepath:
        return 0
    folder = os.path.dirname(os.path.abspath(filepath))
    copied, failed = 0, None
    for scene in bpy.data.scenes:
        raw = scene.nbf.cache_dir or "//nbf_cache/"
        if not raw.startswith("//"):
            continue  # an absolute cache folder stays where it is
        old_dir, new_dir = os.path.normpath(cache_dir(scene)), os.path.normpath(os.path.join(folder, raw[2:]))
        if old_dir == new_dir:
            continue
        io.remove_stale_temporaries(new_dir)  # those of a session killed during its save
        for obj in scene.objects:
            for prop in FILE_PROPS:
                stored = getattr(obj.nbf, prop)
                path = resolve(stored)
                if not path or os.path.dirname(path) != old_dir or not os.path.isfile(path):
                    continue
                dest = os.path.join(new_dir, os.path.basename(path))
                if dest not in _PENDING:
                    try:
                        _PENDING[dest] = _copy_beside(path, dest)
                    except OSError as e:
                        failed = failed or e
                        continue
                    copied += 1
                _ADOPTED.append((obj.name, prop, stored))
                setattr(obj.nbf, prop, "//" + os.path.relpath(dest, folder).replace(os.sep, "/"))
    if failed is not None:
        raise failed
    return copied


def _copy_beside(path: str, dest: str) -> str:
    """A copy of `path` in a temporary file beside `dest`, removed again where the copy fails."""
    folder = os.path.dirname(dest)
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=io.temporary_prefix(), suffix=os.path.splitext(dest)[1], dir=folder)
    os.close(fd)
    try:
        shutil.copy2(path, tmp)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return tmp


def _discard_pending() -> None:
    for tmp in _PENDING.values():
        try:
            os.unlink(tmp)
        except OSError:
            pass
    _PENDING.clear()


def adoption_done(filepath: str = "") -> None:
    """save_post: the copies take their places beside the saved file; a session now at the new
    path keeps the new paths; otherwise (Save Copy, an autosave) the session is where it was and
    gets its old paths back."""
    for dest, tmp in list(_PENDING.items()):
        try:
            os.replace(tmp, dest)
        except OSError as e:
            print(f"NBF: could not put {os.path.basename(dest)} beside {filepath}: {e}")
    _PENDING.clear()
    here = os.path.abspath(bpy.data.filepath) if bpy.data.filepath else ""
    if not filepath or here != os.path.abspath(filepath):
        _restore_links()
    _ADOPTED.clear()


def adoption_failed(filepath: str = "") -> None:
    """save_post_fail: the save wrote nothing, so the copies go and the objects get their links
    back, as they were before it."""
    _discard_pending()
    _restore_links()
    _ADOPTED.clear()


def _restore_links() -> None:
    for name, prop, stored in _ADOPTED:
        obj = bpy.data.objects.get(name)
        if obj is not None:
            setattr(obj.nbf, prop, stored)


def _safe(name: str) -> str:
    """A name's characters that are safe in a file name (the others become '_')."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip(".") or "object"


def object_stem(obj) -> str:
    """The cache file stem of an object: its name where that is a safe file name, else the safe
    characters plus a hash of the exact name, so names that differ only in unsafe characters
    ("Rock A", "Rock_A", two all-non-ASCII names) or only in case (on case-insensitive disks) never
    share files."""
    name = obj.name
    safe = _safe(name)
    twins = [o for o in bpy.data.objects if o.name != name and o.name.lower() == name.lower()]
    if safe == name and not twins and len(name) <= STEM_MAX:
        return name
    # a long name is cut (a file name holds 255 bytes, and the stem gets suffixes), its hash kept
    return f"{safe[:STEM_MAX]}-{io.name_digest(name)}"


STEM_MAX = 100  # characters of a name kept in a cache file's name


def bake_path(scene, obj) -> str:
    return os.path.join(cache_dir(scene), f"{object_stem(obj)}.nbfbake.npz")


def follow_rename(scene, obj) -> int:
    """An object renamed since its bake: its links point at cache files named after its old name.
    Those files are given its new name too (hard links, or copies where the disk has none; the old
    names stay, so an undone rename still finds them) and the links point there, so Bake Transport,
    Train and Encode skip what is unchanged instead of baking and training it again.

    Only where the old name is nobody's now: a copy of a baked object shares the original's link
    (the original still has that name), and bakes its own. Returns the number of files linked."""
    old = resolve(obj.nbf.bake_file)
    new = bake_path(scene, obj)
    if not old or old == new or not os.path.isfile(old) or (os.path.exists(new) and not _same_file(old, new)):
        return 0  # the new name's own bake (another object's before, or a stale one) is not this one
    folder, name = os.path.split(old)
    if os.path.normpath(folder) != os.path.normpath(os.path.dirname(new)) or not name.endswith(".nbfbake.npz"):
        return 0  # another cache folder (a changed Cache Folder setting) is not a rename
    stem, new_stem = name.removesuffix(".nbfbake.npz"), object_stem(obj)
    others = [o for o in bpy.data.objects if o != obj]
    if any(o.nbf.bake_file and resolve(o.nbf.bake_file) == old for o in others) or _stem_taken(stem, others):
        return 0
    linked = 0
    for prop in FILE_PROPS:
        path = resolve(getattr(obj.nbf, prop))
        base = os.path.basename(path)
        if not path or os.path.dirname(path) != folder or not base.startswith(stem + ".") or not os.path.isfile(path):
            continue
        target = os.path.join(folder, new_stem + base[len(stem):])
        if os.path.exists(target) and not _same_file(path, target):
            continue  # a stale file of the new name: the step makes this one anew
        # (a model's checkpoint goes too: a cancelled Train resumes under the new name)
        for src, dst in ((path, target), (path + ".checkpoint", target + ".checkpoint")):
            if os.path.isfile(src) and not os.path.exists(dst):
                _link_or_copy(src, dst)
                linked += 1
        setattr(obj.nbf, prop, stored_path(target))
    return linked


def _same_file(a: str, b: str) -> bool:
    """One file under both names: a hard link, or one name on a disk that ignores case."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _link_or_copy(src: str, dst: str) -> None:
    """dst as a hard link of src, or where the disk has none a copy (written beside and renamed)."""
    try:
        os.link(src, dst)
    except OSError:
        with io.atomic_path(dst) as tmp:
            shutil.copy2(src, tmp)


def _stem_taken(stem: str, objects) -> bool:
    """Whether one of `objects` has this cache file stem (object_stem, called only for names that
    could give it: it compares every object's name)."""
    head = stem.rsplit("-", 1)[0]
    for o in objects:
        if o.name == stem:
            return True
        if "-" in stem and _safe(o.name)[:STEM_MAX] == head \
                and object_stem(o) == stem:
            return True
    return False


def stored_path(path: str) -> str:
    """Relative ('//…') when the .blend is saved, so a moved project still resolves."""
    if bpy.data.filepath:
        try:
            return bpy.path.relpath(path)
        except ValueError:  # another drive on Windows
            return path
    return path


def resolve(path: str) -> str:
    return os.path.abspath(bpy.path.abspath(path)) if path else ""


NAME_BYTES = 255  # Blender's longest data-block name, in UTF-8 bytes; a longer one is cut


def result_image_name(obj) -> str:
    """NBF_<object>; where that is past Blender's name limit (an object name of 252 bytes or
    more), cut to fit with a hash of the whole object name, so that Blender keeps the name as
    given and two long names that share a start do not share an image."""
    return io.cut_to(f"NBF_{obj.name}", NAME_BYTES, obj.name)


def result_image_owned(name: str) -> bool:
    """Whether an object has `name` as its result_image_name (a long name's is cut: every object
    of such a name is checked)."""
    if name[4:] in bpy.data.objects:
        return True
    return len(name.encode("utf-8")) >= NAME_BYTES - 9 and any(
        len(o.name.encode("utf-8")) > NAME_BYTES - 4 and result_image_name(o) == name for o in bpy.data.objects)


def write_result_image(obj, texture: np.ndarray, pack: bool = True):
    """texture: (S, S, 4) float32 in bpy row order -> bpy.data.images['NBF_<object>'].

    Packed into the .blend unless `pack` is False (live updates: the save_pre handler packs then).
    """
    s = texture.shape[0]
    name = result_image_name(obj)
    image = bpy.data.images.get(name)
    if image is not None and (tuple(image.size) != (s, s) or not image.is_float):
        # a new image in its place for every user (the material's NBF Texture node among them):
        # the live pass writes images without wiring materials again
        new = bpy.data.images.new(name + ".nbf-resized", s, s, alpha=True, float_buffer=True)
        image.user_remap(new)
        bpy.data.images.remove(image)
        new.name = name
        image = new
    if image is None:
        image = bpy.data.images.new(name, s, s, alpha=True, float_buffer=True)
    # set only where they differ: assigning either, even its own value, frees the image's buffer,
    # and the next foreach_set reloads it (2-6 ms a live step at 256^2, benchmarks/live_step.py)
    if image.colorspace_settings.name != 'Linear Rec.709' and 'Linear Rec.709' in _colorspaces():
        image.colorspace_settings.name = 'Linear Rec.709'
    if image.alpha_mode != 'STRAIGHT':
        image.alpha_mode = 'STRAIGHT'
    image.pixels.foreach_set(np.ascontiguousarray(texture, dtype=np.float32).ravel())
    image.update()
    if pack:
        image.pack()  # the shaded texture lives in the .blend
    return image


def _colorspaces():
    try:
        return {i.identifier for i in bpy.types.ColorManagedInputColorspaceSettings.bl_rna.properties["name"].enum_items}
    except Exception:  # pragma: no cover
        return set()


def _objects_using(material) -> int:
    return sum(1 for o in bpy.data.objects if any(s.material == material for s in o.material_slots))


def wire_material(obj, image, uv_name: str) -> None:
    """Show `image` on `obj` as emission through an NBF output node; the user's nodes stay as they are.

    A material shared with other objects is copied first, so each object shows its own texture.
    """
    if not obj.material_slots:
        obj.data.materials.append(bpy.data.materials.new(f"NBF {obj.name}"))
    for slot in obj.material_slots:
        mat = slot.material
        if mat is None:
            mat = bpy.data.materials.new(f"NBF {obj.name}")
            slot.material = mat
        elif _objects_using(mat) > 1:
            mat = mat.copy()
            mat.name = f"{slot.material.name} NBF {obj.name}"
            slot.link = 'OBJECT'
            slot.material = mat
        mat.use_nodes = True
        nodes, links = mat.node_tree.nodes, mat.node_tree.links

        def node(kind, name, location):
            n = nodes.get(name)
            if n is None or n.bl_idname != kind:
                if n is not None:
                    nodes.remove(n)
                n = nodes.new(kind)
                n.name = n.label = name
                n.location = location
            return n

        uv = node("ShaderNodeUVMap", "NBF UV", (-700, -400))
        uv.uv_map = uv_name
        tex = node("ShaderNodeTexImage", "NBF Texture", (-500, -400))
        tex.image = image
        emit = node("ShaderNodeEmission", "NBF Emission", (-200, -400))
        emit.inputs["Strength"].default_value = 1.0
        out = node("ShaderNodeOutputMaterial", NBF_OUTPUT, (0, -400))
        out.target = 'ALL'
        links.new(uv.outputs["UV"], tex.inputs["Vector"])
        links.new(tex.outputs["Color"], emit.inputs["Color"])
        links.new(emit.outputs["Emission"], out.inputs["Surface"])
        for n in nodes:
            if n.type == 'OUTPUT_MATERIAL':
                n.is_active_output = n == out


def unwire_material(obj) -> None:
    """Make the user's own output active again (the NBF nodes stay, inactive)."""
    for slot in obj.material_slots:
        mat = slot.material
        if mat is None or mat.node_tree is None:
            continue
        outs = [n for n in mat.node_tree.nodes if n.type == 'OUTPUT_MATERIAL']
        own = [n for n in outs if n.name != NBF_OUTPUT]
        if own:
            for n in outs:
                n.is_active_output = n == own[0]


def redraw(context) -> None:
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        if area.type in ('VIEW_3D', 'PROPERTIES'):
            area.tag_redraw()

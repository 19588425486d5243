"""Atomic file writes and image output. Every write goes to a temporary file, then os.replace."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import tempfile
import threading

import numpy as np

from .errors import InputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def name_stem(name: str, limit: int = 255) -> str:
    """A file name stem for an object's name, which Blender lets hold '/' and '\\' (with '..', a
    path outside the output folder): those become '_', with a hash of the exact name, so that 'a/b'
    and 'a_b' do not share a file; a stem past `limit` UTF-8 bytes (a file name holds 255, and
    Blender's names reach 255 too) is cut to fit, with the hash. The batch script names its files
    by the same rule."""
    safe = name.replace("/", "_").replace("\\", "_")
    if safe != name:
        safe += "-" + name_digest(name)
    return cut_to(safe, limit, name)


def name_digest(name: str) -> str:
    """8 hex digits of a hash of `name`, which tell apart names that a cut or a replacement made
    the same."""
    return hashlib.sha1(name.encode("utf-8")).hexdigest()[:8]


def cut_to(text: str, limit: int, name: str) -> str:
    """`text` where it fits in `limit` UTF-8 bytes, else cut to fit with name_digest(name)."""
    if len(text.encode("utf-8")) <= limit:
        return text
    return text.encode("utf-8")[:limit - 9].decode("utf-8", "ignore") + "-" + name_digest(name)


def temporary_prefix() -> str:
    """The start of the name of a temporary file this process writes, `.tmp-<process id>-`: a
    writer killed mid-write (a SIGKILL during a checkpoint's write) leaves its temporary file for
    good, and the process id in its name lets the next run tell it from one being written now
    (remove_stale_temporaries, docs/robustness.md)."""
    return f".tmp-{os.getpid()}-"


_TEMPORARY = re.compile(r"\.tmp-(\d+)-")


def remove_stale_temporaries(folder: str) -> int:
    """Remove the temporary files in `folder` of writers whose process is gone (killed or crashed
    mid-write); those of a process that may still run are kept. Returns how many were removed."""
    try:
        names = os.listdir(folder)
    except OSError:
        return 0
    removed = 0
    for name in names:
        match = _TEMPORARY.match(name)
        if match and not process_alive(int(match.group(1))):
            with contextlib.suppress(OSError):
                os.unlink(os.path.join(folder, name))
                removed += 1
    return removed


def process_alive(pid: int) -> bool:
    """Whether process `pid` may still run; True wherever that is not known for certain, so that
    nothing a running process uses is ever removed."""
    if pid == os.getpid():
        return True
    if os.name == "nt":  # os.kill would end the process there, not probe it
        try:
            import ctypes

            kernel = ctypes.windll.kernel32
            handle = kernel.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
            if not handle:
                return kernel.GetLastError() != 87  # ERROR_INVALID_PARAMETER: no such process
            code = ctypes.c_ulong()
            ok = kernel.GetExitCodeProcess(handle, ctypes.byref(code))
            kernel.CloseHandle(handle)
            return not ok or code.value == 259  # STILL_ACTIVE
        except Exception:  # noqa: BLE001 - unknown: it may run
            return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process, or no permission to ask: it runs
        return True
    return True


@contextlib.contextmanager
def atomic_path(path: str):
    """Yields a temporary path beside `path`; on success it replaces `path`, on failure it vanishes."""
    folder = os.path.dirname(os.path.abspath(path)) or "."
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=temporary_prefix(), suffix=os.path.splitext(path)[1], dir=folder)
        os.close(fd)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; the result should read like any new file
    except OSError as e:
        raise InputError(f"cannot write to {folder}: {os_reason(e)}") from e
    try:
        yield tmp
        # again: a writer that replaces the file (safetensors' save_file) leaves it 0600
        os.chmod(tmp, 0o666 & ~_umask())
        with open(tmp, "rb+") as f:  # on disk before it takes the old file's place
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        error = e if isinstance(e, OSError) else as_os_error(e)
        if error is not None:
            raise InputError(f"cannot write {os.path.basename(path)}: {os_reason(error)}; "
                             "the earlier file is intact") from e
        raise


def os_reason(e: OSError) -> str:
    """Why a write failed, in words: a full disk and a read-only file system said as such (a
    read-only one was reported as `permission denied`, a full disk by its bare strerror or, from
    safetensors, as `SafetensorError … os error 28`; docs/robustness.md)."""
    import errno

    code = getattr(e, "errno", None)
    if code in (errno.ENOSPC, getattr(errno, "EDQUOT", -1)):
        return f"the disk is full ({e.strerror or 'no space left'}): nothing was replaced"
    if code == errno.EROFS:
        return "it is on a read-only file system"
    return e.strerror or str(e)


_OS_ERROR = re.compile(r"os error (\d+)")


def as_os_error(e: BaseException) -> OSError | None:
    """The OSError inside a library's own exception that only names it in its text (safetensors'
    Rust writer raises SafetensorError("… I/O error: No space left on device (os error 28)")), or
    None where there is none."""
    match = _OS_ERROR.search(str(e))
    if match is None:
        return None
    code = int(match.group(1))
    return OSError(code, os.strerror(code))


@contextlib.contextmanager
def quiet_output():
    """Silence a library's own messages while it reads a file: the C libraries' on file descriptor
    2 (OpenEXR prints its parse errors there before Python sees them) and the OpenEXR binding's
    warnings printed to sys.stdout ("Warning: Exception raised reading pixel data ..." for a
    truncated file); the caller turns the failure into one line. Both are the process's, so one
    thread at a time holds them (a live-pass worker and the UI thread may read EXRs together:
    crossed exits would leave output silenced for good)."""
    with _QUIET_LOCK, contextlib.redirect_stdout(_NULL_TEXT):
        try:
            saved = os.dup(2)
        except OSError:  # no descriptor 2 (some embedded hosts): nothing more to silence
            yield
            return
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 2)
                yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


_QUIET_LOCK = threading.RLock()


class _NullText:
    """A text stream that drops what is written to it."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


_NULL_TEXT = _NullText()


def atomic_savez(path: str, **arrays) -> None:
    """np.savez's file (an uncompressed .npz, each array a member with its CRC-32), written
    atomically. Its archive is closed here whatever happens: np.savez leaves it open when a write
    fails (a full disk), and its ZipFile.__del__ later printed a traceback on stderr after the
    one-line error (docs/robustness.md)."""
    import zipfile

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f, zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_STORED,
                                                   allowZip64=True) as archive:
            for key, value in arrays.items():
                with archive.open(key + ".npy", "w", force_zip64=True) as member:  # zip64 always, as np.savez writes it
                    np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def _strict(data):
    """`data` with every NaN and infinity as None: JSON has no such numbers (json.dump would write
    Infinity, which strict parsers refuse)."""
    if isinstance(data, float):
        return data if np.isfinite(data) else None
    if isinstance(data, dict):
        return {k: _strict(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_strict(v) for v in data]
    return data


def atomic_write_json(path: str, data) -> None:
    """Strict JSON: a NaN or infinite number (an error against a black reference) is written null."""
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            json.dump(_strict(data), f, indent=2, sort_keys=True, allow_nan=False)
            f.write("\n")


def write_exr(path: str, rgba: np.ndarray, header: dict | None = None, half: bool = False,
              atomic: bool = True) -> None:
    """(H, W, C) float image, row 0 at the top, to OpenEXR, atomically (atomic=False: straight to
    `path`, for a caller that writes to a temporary file of its own)."""
    import OpenEXR

    px = np.ascontiguousarray(rgba, dtype=np.float16 if half else np.float32)
    name = "RGBA" if px.shape[2] == 4 else "RGB"
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    hdr.update(header or {})
    with (atomic_path(path) if atomic else contextlib.nullcontext(path)) as tmp:
        write_exr_checked(tmp, hdr, {name: px}, path)


def write_exr_checked(tmp: str, header: dict, channels: dict, path: str) -> None:
    """OpenEXR.File(header, channels) written to `tmp`, and checked whole before it may replace
    `path`: OpenEXR reports no error where its last flush fails (a full disk, a file size limit),
    and the cut-short file would replace a good one. A failure is an OSError naming `path`, which
    atomic_path turns into one line ("... the earlier file is intact")."""
    import OpenEXR

    try:
        with quiet_output():
            with OpenEXR.File(header, channels) as f:
                f.write(tmp)
    except RuntimeError as e:  # OpenEXR's own errors
        raise OSError(f"{e}") from e
    if not exr_whole(tmp):
        raise OSError("it did not read back whole (a full disk?)")


def exr_whole(path: str) -> bool:
    """Whether an EXR file holds all of its data. For a single-part scanline file (what NBF writes)
    from its offset table alone, without decoding: each chunk's offset lies in the file and the
    last chunk (its y, its size, its data) ends where the file ends. Other layouts are read back."""
    import struct

    size = os.path.getsize(path)
    try:
        with open(path, "rb") as f:
            magic, version = struct.unpack("<iI", f.read(8))
            if magic != 20000630 or version & 0x1E00:  # tiled, long names, deep or multi-part: read back
                return _exr_reads_back(path)
            while True:  # the header's attributes, up to an empty name
                name = _cstring(f)
                if not name:
                    break
                _cstring(f)  # the type
                f.seek(struct.unpack("<i", f.read(4))[0], 1)
            table = f.tell()
            first = struct.unpack("<Q", f.read(8))[0]
            count = (first - table) // 8
            if count < 1 or first > size or (first - table) % 8:
                return False
            f.seek(table)
            offsets = struct.unpack(f"<{count}Q", f.read(8 * count))
            last = max(offsets)
            if any(not table < o <= size - 8 for o in offsets):
                return False
            f.seek(last)
            _, data = struct.unpack("<ii", f.read(8))
            return last + 8 + data == size
    except (OSError, struct.error, ValueError):
        return False


def _cstring(f) -> bytes:
    out = bytearray()
    while True:
        c = f.read(1)
        if not c:
            raise ValueError("the file ends inside its header")
        if c == b"\0":
            return bytes(out)
        out += c


def _exr_reads_back(path: str) -> bool:
    import OpenEXR

    try:
        with quiet_output(), OpenEXR.File(path) as back:
            return bool(back.parts) and all(c.pixels is not None for p in back.parts for c in p.channels.values())
    except Exception:  # noqa: BLE001 - any failure to read it is a file not whole
        return False


def tonemap_srgb8(rgb: np.ndarray, exposure: float | None = None) -> np.ndarray:
    """Linear HDR -> 8-bit sRGB preview; exposure defaults to mapping the 99th percentile to 1."""
    rgb = np.nan_to_num(np.asarray(rgb, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0).clip(min=0)
    if exposure is None:
        p = np.percentile(rgb, 99) if rgb.size else 1.0
        exposure = 1.0 / p if p > 0 else 1.0
    x = np.clip(rgb * exposure, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return (srgb * 255.0 + 0.5).astype(np.uint8)


def write_png(path: str, rgb8: np.ndarray, atomic: bool = True) -> None:
    """(H, W, 3) uint8, row 0 at the top, as PNG with zlib only (no imaging library needed);
    atomically, or with atomic=False straight to `path`."""
    import struct
    import zlib

    h, w = rgb8.shape[:2]
    raw = b"".join(b"\x00" + np.ascontiguousarray(rgb8[r, :, :3]).tobytes() for r in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    with (atomic_path(path) if atomic else contextlib.nullcontext(path)) as tmp:
        with open(tmp, "wb") as f:
            f.write(png)


def load_model_file(path: str, what: str, build, remedy: str):
    """Read a safetensors model: build(metadata, tensors) makes the model and raises InputError for
    a file of another kind or version. Any other failure, and weights that do not match the stored
    model_hash, become a one-line InputError naming `what` and the `remedy`."""
    try:
        from safetensors import safe_open
    except ImportError as e:  # pragma: no cover - depends on the install
        raise InputError("the safetensors module is missing: install it from the NBF preferences") from e
    try:
        with safe_open(path, framework="numpy") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        model = build(meta, tensors)
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"cannot read {what} {os.path.basename(path)}: {e}; {remedy}") from e
    if meta.get("model_hash") != model.hash:
        raise InputError(f"{os.path.basename(path)} is corrupted (its weights do not match its hash): {remedy}")
    return model

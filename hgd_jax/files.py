"""Reading the project's files: one error type for a file that exists but cannot be read.

Every reader of a file the project writes or takes (parameter files, training states,
dataset and label shards, manifests, MANO and OakInk pickles, ACRONYM grasp files, meshes)
raises

- ``FileNotFoundError`` when the file is not there, and
- :class:`FileFormatError` (a ``ValueError``) when it is there but is not what the reader
  expects: truncated, random bytes, an empty file, another program's file, a file of the
  right kind with a missing field or a wrong shape.  The message starts with the path and
  says what is wrong; ``.path`` holds the path and ``.what`` the kind of file expected.

The helpers here turn the libraries' own exceptions (``zipfile.BadZipFile``, ``EOFError``,
``pickle.UnpicklingError``, numpy's advice about ``allow_pickle``, ``json.JSONDecodeError``)
into that error, so a caller catches one type.
"""
from __future__ import annotations

import importlib
import io
import json
import lzma
import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import tokenize
import zipfile
import zlib
from pathlib import Path

import numpy as np

# What a damaged file can make the libraries raise while reading it (a flipped bit in a zip
# header can name an unknown compression method, NotImplementedError, or set the encrypted
# flag, RuntimeError; a cut header fails struct.unpack, struct.error; a flipped bit in a .npy
# member's header dict, read before the member's CRC is checked, fails numpy's parse of it,
# SyntaxError, or its tokenizer, tokenize.TokenError; a damaged dtype in a pickle makes numpy's
# unpickling raise SystemError, "bad argument to internal function")
_READ_ERRORS = (zipfile.BadZipFile, EOFError, pickle.UnpicklingError, ValueError, KeyError, TypeError,
                IndexError, AttributeError, zlib.error, UnicodeDecodeError, OSError, OverflowError,
                MemoryError, ImportError, RuntimeError, struct.error, lzma.LZMAError, SyntaxError,
                tokenize.TokenError, SystemError)


class FileFormatError(ValueError):
    """A file exists but is not a readable ``what``: ``str(e)`` starts with the path."""

    def __init__(self, path, what: str, problem: str):
        self.path, self.what, self.problem = os.fspath(path), what, problem
        super().__init__(f"{self.path}: not a readable {what} ({problem})")

    def __reduce__(self):  # pickles (from a reader's child process) with its three fields
        return type(self), (self.path, self.what, self.problem)


def _check_exists(path, what: str) -> Path:
    p = Path(os.fspath(path))
    if not p.is_file():
        raise FileNotFoundError(f"no {what} at {p}")
    return p


def describe(e: BaseException) -> str:
    """A one-line description of a reading library's exception ``e``, for :class:`FileFormatError`."""
    return _problem(e)


def _problem(e: BaseException) -> str:
    msg = str(e).split("\n")[0]
    if "allow_pickle" in msg:  # numpy's advice does not apply: our files never hold objects
        msg = "it holds Python objects or is not a numpy file"
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


NPY_MAGIC = b"\x93NUMPY"


def read_npz(path, what: str = "numpy .npz file") -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` file, each member's CRC checked before it is parsed.

    FileNotFoundError when missing; :class:`FileFormatError` when damaged or not an npz."""
    p = _check_exists(path, what)
    try:
        with open(p, "rb") as f:
            if f.read(len(NPY_MAGIC)) == NPY_MAGIC:
                raise FileFormatError(p, what, "a single .npy array, not an .npz archive")
        out = {}
        with zipfile.ZipFile(p) as zf:
            for name in zf.namelist():
                # Each member's bytes whole, so that its CRC is checked before numpy parses it:
                # a flipped digit of the shape in a member's header would otherwise make numpy
                # read a smaller array and stop before the CRC check.
                buf = io.BytesIO(zf.read(name))
                out[name.removesuffix(".npy")] = np.lib.format.read_array(buf, allow_pickle=False)
        return out
    except FileFormatError:
        raise
    except _READ_ERRORS as e:
        raise FileFormatError(p, what, _problem(e)) from None


def read_format_npz(path, what: str, fmt: str, fields, version: int) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file of one of our formats: its 0-d ``format`` string is
    ``fmt``, every name in ``fields`` is present and its ``version`` is at most ``version``.

    FileNotFoundError when missing; :class:`FileFormatError` naming the file otherwise."""
    a = read_npz(path, what)
    if "format" not in a or a["format"].shape != () or str(a["format"]) != fmt:
        raise FileFormatError(path, what, f"no 'format' = {fmt!r}")
    for k in fields:
        field(a, k, path, what)
    found = interpret(path, what, lambda: int(a["version"].item()))
    if found > version:
        raise FileFormatError(path, what, f"version {found} is newer than {version}")
    return a


def check_shapes(arrays: dict, want: dict, path, what: str) -> None:
    """:class:`FileFormatError` naming the first field of ``want`` (name -> shape) whose array
    has another shape."""
    for key, shape in want.items():
        if np.shape(arrays[key]) != tuple(shape):
            raise FileFormatError(path, what, f"{key} has shape {np.shape(arrays[key])}, expected {tuple(shape)}")


def read_json(path, what: str = "JSON file"):
    """The parsed JSON of ``path``; FileNotFoundError / :class:`FileFormatError`."""
    p = _check_exists(path, what)
    try:
        return json.loads(p.read_text())
    except _READ_ERRORS as e:
        raise FileFormatError(p, what, _problem(e)) from None


def read_pickle(path, unpickler: type[pickle.Unpickler], what: str, **kwargs):
    """Unpickle ``path`` with ``unpickler`` (a restricted :class:`pickle.Unpickler` subclass:
    callers allow only the classes their format needs); FileNotFoundError / :class:`FileFormatError`."""
    p = _check_exists(path, what)
    try:
        with open(p, "rb") as fh:
            return unpickler(fh, **kwargs).load()
    except _READ_ERRORS as e:
        raise FileFormatError(p, what, _problem(e)) from None


def field(arrays: dict, key: str, path, what: str) -> np.ndarray:
    """``arrays[key]``, or :class:`FileFormatError` naming the missing field."""
    if key not in arrays:
        raise FileFormatError(path, what, f"no field {key!r}")
    return arrays[key]


def interpret(path, what: str, build):
    """``build()`` (which reads fields of an already-parsed file), with the exceptions a
    damaged file's contents make it raise (a missing key, a wrong shape or type, a value that
    will not convert) turned into :class:`FileFormatError` naming ``path``."""
    try:
        return build()
    except FileFormatError:
        raise
    except _READ_ERRORS as e:
        raise FileFormatError(path, what, _problem(e)) from None


def check_zip_directory(path, what: str = "numpy .npz file") -> None:
    """Cheap check that ``path`` is a complete zip archive (its central directory at the end
    reads, as a truncated file's does not); :class:`FileFormatError` otherwise.  Reads the
    directory only, not the members."""
    p = _check_exists(path, what)
    try:
        with zipfile.ZipFile(p) as z:
            z.infolist()
    except _READ_ERRORS as e:
        raise FileFormatError(p, what, _problem(e)) from None


def _send(stream, obj) -> None:
    data = pickle.dumps(obj)
    stream.write(len(data).to_bytes(8, "little") + data)
    stream.flush()


def _recv(stream):
    head = stream.read(8)
    size = int.from_bytes(head, "little")
    data = stream.read(size) if len(head) == 8 else b""
    if len(head) < 8 or len(data) < size:  # the other end closed or died
        raise EOFError
    return pickle.loads(data)


def serve_reader(target: str) -> None:
    """The child process of :class:`IsolatedReader` (``target``: ``"module:function"``): reads a
    path from stdin, answers ``("ok", reader(path))`` or ``("raise", exception)`` on stdout."""
    module, name = target.split(":")
    reader = getattr(importlib.import_module(module), name)
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # what the reader prints must not enter the answer pipe
    while True:
        try:
            path = _recv(inp)
        except EOFError:  # the parent closed its end
            return
        try:
            answer = ("ok", reader(path))
        except BaseException as e:  # noqa: BLE001 - passed on to the caller, who raises it
            answer = ("raise", e)
        try:
            _send(out, answer)
        except Exception as e:  # noqa: BLE001 - an answer that does not pickle goes back as text
            _send(out, ("raise", RuntimeError(f"{type(e).__name__}: {e}")))


class IsolatedReader:
    """``reader(path)`` run in a long-lived child process, so that a library that crashes or
    hangs on a damaged file (HDF5 does on some damaged headers) costs a
    :class:`FileFormatError` naming the file, not the interpreter.

    ``reader`` is a module-level function (the child imports it by name, with this process's
    ``sys.path``; it does not import the caller's ``__main__``); its result and exceptions come
    back pickled.  The child starts on the first call (about 2 s: it imports the package),
    serves the calls in turn, and is started again after a crash or after a read that gave no
    answer within ``timeout`` seconds (then killed).
    """

    def __init__(self, reader, what: str, timeout: float = 60.0):
        self.target = f"{reader.__module__}:{reader.__qualname__}"
        self.what, self.timeout = what, float(timeout)
        self._proc = None
        self._lock = threading.Lock()

    def _start(self) -> None:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        code = f"from hgd_jax.files import serve_reader; serve_reader({self.target!r})"
        self._proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, env=env)

    def close(self) -> None:
        """Stop the child process (the next call starts another)."""
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait(5)
            self._proc.stdin.close()
            self._proc.stdout.close()
            self._proc = None

    def __call__(self, path, timeout: float | None = None):
        p = _check_exists(path, self.what)
        wait = self.timeout if timeout is None else float(timeout)
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                self.close()
                self._start()
            try:
                _send(self._proc.stdin, str(p))
                if not select.select([self._proc.stdout], [], [], wait)[0]:
                    self.close()
                    raise FileFormatError(p, self.what, f"the reader gave no answer within {wait:g} s and was stopped")
                kind, value = _recv(self._proc.stdout)
            except (EOFError, OSError):
                code = self._proc.wait(5)
                self.close()
                how = f"signal {-code}" if code < 0 else f"exit code {code}"
                raise FileFormatError(p, self.what, f"the reader's process died reading it ({how})") from None
        if kind == "raise":
            raise value
        return value

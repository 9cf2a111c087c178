"""Run an ingest in a disposable child process, so a crashing decoder takes down only that child.

Native decoders abort the whole process on some hostile input (python-gdcm throws an uncaught
C++ exception on a junk JPEG 2000 codestream: SIGABRT). :func:`ingest_isolated` runs
:func:`worker.imaging.ingest.ingest_to` in a fresh child forked from a forkserver that has
imported the imaging stack once (a fork costs milliseconds, not a second of imports), waits for
its answer, and turns a child that died or overran its time into an ``ImageValidationError``:
``undecodable-pixel-data`` or ``ingest-timeout``. Memory the decode needed goes back to the system
when the child exits, so the caller's footprint does not grow with the upload.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from multiprocessing.connection import Connection
from multiprocessing.process import AuthenticationString  # type: ignore[attr-defined]  # not in typeshed
from pathlib import Path

from worker.imaging.errors import ImageValidationError, UploadLimits, resource_error
from worker.imaging.meta import ImageMeta

_context = None
# An ingest child is killed after 30 s plus 1 s per 4 MiB of input (a 1 GiB volume took about a minute;
# a junk JPEG 2000 box makes a decoder spin forever, holding a slot until then).
INGEST_BASE_TIMEOUT_S = 30.0
INGEST_BYTES_PER_S = 4 * 1024**2


def ingest_timeout_s(total_bytes: int) -> float:
    """Seconds an ingest of ``total_bytes`` of input may take before its child is killed."""
    return INGEST_BASE_TIMEOUT_S + total_bytes / INGEST_BYTES_PER_S


def _forkserver():
    """The forkserver context, with the imaging stack preloaded (set before the server starts)."""
    global _context
    if _context is None:
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(["worker.imaging.ingest"])
        _context = context
    return _context


def _child(sender: Connection, paths: list[Path], dest: Path, workdir: Path, limits: UploadLimits) -> None:
    """The child's body: ingest, then send ``("ok", meta)``, ``("refused", error)`` or ``("failed", type)``."""
    # imported here, not at the top: the calling process (the API) never loads SimpleITK or numpy
    from worker.imaging.ingest import ingest_to  # noqa: PLC0415

    outcome: tuple[str, object]
    try:
        outcome = ("ok", ingest_to(paths, dest=dest, workdir=workdir, limits=limits))
    except ImageValidationError as error:
        outcome = ("refused", error)
    except MemoryError:
        outcome = ("refused", ImageValidationError("too-large", "the image does not fit in the memory available"))
    except OSError as error:
        refusal = resource_error(error)
        outcome = ("refused", refusal) if refusal is not None else ("failed", type(error).__name__)
    except Exception as error:  # noqa: BLE001  (a bug: reported by type only, its text may name server paths)
        outcome = ("failed", type(error).__name__)
    sender.send(outcome)
    sender.close()


@contextmanager
def _as_multiprocessing_parent() -> Iterator[None]:
    """Let a Celery prefork (billiard) pool child, retrieving a PACS series, start the ingest child.

    To ``multiprocessing`` such a child is daemonic, and daemonic processes may not have children lest
    they be orphaned; and its authkey is billiard's, which refuses to be pickled for the forkserver.
    For the one ``Process`` made and started inside, the current process is a plain parent with the
    same key as multiprocessing's own type. The ingest child comes from the forkserver and
    :func:`ingest_isolated` joins or kills it before returning, so nothing outlives the caller.
    """
    config = multiprocessing.current_process()._config  # type: ignore[attr-defined]  # private, no setter
    saved = dict(config)
    config["daemon"] = False
    config["authkey"] = AuthenticationString(bytes(config["authkey"]))
    try:
        yield
    finally:
        config.clear()
        config.update(saved)


def ingest_isolated(
    paths: Sequence[Path], *, dest: Path, workdir: Path, limits: UploadLimits, timeout_s: float
) -> ImageMeta:
    """:func:`~worker.imaging.ingest.ingest_to` in a child process; blocks until it answers or dies.

    Raises the child's ``ImageValidationError``; ``undecodable-pixel-data`` when the child died
    (killed by a signal or exited without answering: a decoder crashed); ``ingest-timeout`` when
    it ran longer than ``timeout_s`` seconds (it is killed); ``RuntimeError`` for an unexpected
    error in the child (a bug). Whatever the child left in ``dest`` or ``workdir`` stays: the
    caller removes its staging folder.
    """
    context = _forkserver()
    receiver, sender = context.Pipe(duplex=False)
    with _as_multiprocessing_parent():
        process = context.Process(
            target=_child, args=(sender, list(paths), dest, workdir, limits), name="registrar-ingest", daemon=True
        )
        process.start()
    sender.close()
    outcome = None
    try:
        if not receiver.poll(timeout_s):
            process.kill()
            raise ImageValidationError(
                "ingest-timeout", f"reading the upload took longer than {timeout_s:g} s and was stopped"
            )
        try:
            outcome = receiver.recv()
        except EOFError:  # the child died before answering
            outcome = None
    finally:
        receiver.close()
        process.join(timeout=10)
        if process.exitcode is None:
            process.kill()
            process.join()
    if outcome is None:
        raise ImageValidationError(
            "undecodable-pixel-data",
            f"the upload's pixel data could not be decoded: its decoder crashed (exit status {process.exitcode})",
        )
    kind, value = outcome
    if kind == "ok":
        return value
    if kind == "refused":
        raise value
    msg = f"the ingest process failed with {value}"
    raise RuntimeError(msg)

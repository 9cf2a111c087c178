"""``registrar serve | worker | run | migrate | warm-up | openapi``."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path


def serve(args: argparse.Namespace) -> None:
    """The API; with the embedded broker (and no --no-worker) also one real worker process beside it."""
    import uvicorn

    from service.config import load_settings
    from service.main import create_app

    settings = load_settings()
    host, port = args.host or settings.host, args.port or settings.port
    if settings.dev:
        if "dev" in settings.key_digests.values():
            print(f"registrar: development mode; API key for tenant 'dev': {settings.dev_key}", flush=True)
        os.environ["REGISTRAR_DEV_KEY"] = settings.dev_key  # the embedded worker signs callbacks with the same secret
    worker = None
    if settings.embedded_broker and not args.no_worker:
        settings.ready_needs_worker = True  # /readyz waits for the worker's kernels (a cold first job otherwise)
        worker = subprocess.Popen([sys.executable, "-m", "worker"], env=os.environ.copy())
    try:
        if settings.api_workers > 1:
            # Each process builds its app from the environment (service.main.app_from_environment).
            os.environ["REGISTRAR_READY_NEEDS_WORKER"] = str(settings.ready_needs_worker)
            uvicorn.run(
                "service.main:app_from_environment",
                factory=True,
                workers=settings.api_workers,
                host=host,
                port=port,
                log_level="info",
                access_log=False,
            )
        else:
            uvicorn.run(create_app(settings), host=host, port=port, log_level="info", access_log=False)
    finally:
        if worker is not None:
            worker.send_signal(signal.SIGTERM)
            try:
                worker.wait(timeout=30)
            except subprocess.TimeoutExpired:
                worker.kill()


def worker(args: argparse.Namespace) -> None:
    """A Celery worker: ``python -m worker`` in this process's place (the API side never imports the worker's tasks)."""
    argv = ["--loglevel", args.loglevel] + (["--concurrency", str(args.concurrency)] if args.concurrency else [])
    sys.stdout.flush()
    os.execv(sys.executable, [sys.executable, "-m", "worker", *argv])


def run(args: argparse.Namespace) -> None:
    """Run a pipeline locally on files (NIfTI, a DICOM file, folder of a series, or zip) with a progress bar."""
    from pydantic import ValidationError
    from tqdm import tqdm

    from worker.imaging.errors import ImageValidationError
    from worker.imaging.ingest import ingest
    from worker.pipelines import PIPELINES
    from worker.pipelines.base import PipelineInput, Progress
    from worker.pipelines.errors import PipelineError

    spec = PIPELINES[args.pipeline]
    params = json.loads(Path(args.params).read_text()) if args.params else {}
    if args.landmarks:
        params["landmarks"] = json.loads(Path(args.landmarks).read_text())
    if args.pipeline == "pet-ct" and not (args.fixed and args.moving):
        sys.exit("registrar run pet-ct needs --fixed and --moving")
    if args.pipeline == "dsa-mra" and not (args.mra and args.dsa):
        sys.exit("registrar run dsa-mra needs --mra and at least one --dsa")
    out = Path(args.out)
    scratch = Path(tempfile.mkdtemp(prefix="registrar-run-"))

    def load(path_text: str, index: int) -> PipelineInput:
        path = Path(path_text)
        files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
        work = scratch / f"input-{index}"
        work.mkdir()
        got = ingest(files, workdir=work)
        return PipelineInput(image=got.image, meta=got.meta, dicom_files=got.dicom_files)

    bar = tqdm(total=100, unit="%", bar_format="{l_bar}{bar}| {n:.0f}% {postfix}")

    def report(stage: str, fraction: float) -> None:
        bar.n = round(fraction * 100)
        bar.set_postfix_str(stage)
        bar.refresh()

    try:
        if args.pipeline == "pet-ct":
            inputs = {"fixed": load(args.fixed, 0), "moving": load(args.moving, 1)}
        else:
            inputs = {"mra": load(args.mra, 0), "dsa": [load(p, i + 1) for i, p in enumerate(args.dsa)]}
        model = spec.load_params_model().model_validate(params)
        (scratch / "out").mkdir()
        result = spec.load_run()(inputs, model, Progress(report), scratch / "out")
        report("done", 1.0)
        out.mkdir(parents=True, exist_ok=True)
        for artifact in result.artifacts:
            shutil.copyfile(artifact.path, out / artifact.name)
        summary = spec.result_document({**result.summary, "artifacts": [a.name for a in result.artifacts]})
        (out / "result.json").write_text(json.dumps(summary, indent=2))
    except ValidationError as exc:
        fields = "; ".join(f"params.{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        sys.exit(f"registrar: invalid-params: {fields}")
    except (PipelineError, ImageValidationError) as exc:
        sys.exit(f"registrar: {exc.code}: {exc.detail}")
    finally:
        bar.close()
        shutil.rmtree(scratch, ignore_errors=True)
    print(json.dumps(summary.get("transform", summary.get("views")), indent=2))


def migrate(args: argparse.Namespace) -> None:
    """Apply pending Alembic migrations to ``REGISTRAR_DATABASE_URL`` (the API also does this when it starts)."""
    from service.config import load_settings
    from service.store.db import make_engine, upgrade

    settings = load_settings()
    settings.ensure_dirs()
    engine = make_engine(settings.resolved_database_url)
    try:
        upgrade(engine)
    finally:
        engine.dispose()
    print("registrar: database schema is current", flush=True)


def warm_up(args: argparse.Namespace) -> None:
    """Compile every numba kernel into the cache, or load it from there: ``make`` and the Docker build run this,
    so the first worker of an install (on any data folder) loads compiled kernels instead of compiling them."""
    from worker.kernels.warmup import warm_up as warm_up_kernels

    seconds = warm_up_kernels()  # importing worker.kernels chose the cache folder (worker/kernels/__init__.py)
    print(
        f"registrar: numba kernels warm in {seconds['total']:.1f} s, cache {os.environ['NUMBA_CACHE_DIR']}", flush=True
    )


def openapi_document() -> str:
    from service.config import Settings
    from service.main import create_app

    app = create_app(Settings(dev=True, api_keys="", secret_key="openapi"), run_reaper=False)
    return json.dumps(app.openapi(), indent=2, sort_keys=True) + "\n"


def openapi(args: argparse.Namespace) -> None:
    """Print the OpenAPI document (``--out FILE`` writes it, e.g. openapi/openapi.json)."""
    text = openapi_document()
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)


def main(argv: list[str] | None = None) -> None:
    from service.logs import configure_logging

    configure_logging()
    parser = argparse.ArgumentParser(prog="registrar", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("serve", help="run the API (and an embedded worker with the embedded broker)")
    p.add_argument("--host")
    p.add_argument("--port", type=int)
    p.add_argument("--no-worker", action="store_true", help="do not start the embedded worker process")
    p.set_defaults(func=serve)
    p = sub.add_parser("worker", help="run a Celery worker")
    p.add_argument("--concurrency", type=int)
    p.add_argument("--loglevel", default="INFO")
    p.set_defaults(func=worker)
    p = sub.add_parser("run", help="run a pipeline locally on files")
    p.add_argument("pipeline", choices=["pet-ct", "dsa-mra"])
    p.add_argument("--fixed", help="pet-ct: the CT (NIfTI, DICOM file, series folder or zip)")
    p.add_argument("--moving", help="pet-ct: the PET")
    p.add_argument(
        "--landmarks", help="pet-ct: JSON {fixed_mm: [[x,y,z],…] or [[x,y],…] on the central slices, moving_mm: […]}"
    )
    p.add_argument("--mra", help="dsa-mra: the MRA volume")
    p.add_argument("--dsa", action="append", help="dsa-mra: a DSA view (repeat for several)")
    p.add_argument("--params", help="JSON file of pipeline params")
    p.add_argument("--out", required=True, help="folder for the artifacts and result.json")
    p.set_defaults(func=run)
    p = sub.add_parser("migrate", help="apply pending database migrations")
    p.set_defaults(func=migrate)
    p = sub.add_parser("warm-up", help="compile the numba kernels into their cache (once per install)")
    p.set_defaults(func=warm_up)
    p = sub.add_parser("openapi", help="print the OpenAPI document")
    p.add_argument("--out", help="write to this file instead of stdout")
    p.set_defaults(func=openapi)
    args = parser.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()

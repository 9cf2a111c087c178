"""``create_app(settings)``: the FastAPI application, its routers, problem handlers and lifespan."""

from __future__ import annotations

import asyncio
import fcntl
import gc
import logging
import os
import time
from contextlib import asynccontextmanager
from functools import partial

import anyio.to_thread
from fastapi import FastAPI

from service.api.events import JobStreams
from service.api.job_results import VolumeCache
from service.api.middleware import BodyLimit, SecurityHeaders
from service.api.openapi_links import add_links
from service.api.reads import ReadPool
from service.api.routes import dicomweb, health, images, jobs, navigation, pacs, slices, ui
from service.auth import KeyRing
from service.broker import declare_queue, make_celery, send_callback, send_run
from service.config import Settings, load_settings
from service.dicom.routing import route_received
from service.dicom.scp import StorageSCP
from service.logs import configure_logging
from service.problems import install_handlers
from service.reaper import Reaper, fail_abandoned_uploads
from service.store.artifacts import ArtifactStore
from service.store.db import make_engine, make_sessionmaker, upgrade

log = logging.getLogger("registrar")
DESCRIPTION = (
    "Registers and fuses multimodal medical images: DSA/MRA (hybrid 2D/3D) and PET/CT (mutual information, "
    "landmarks). Coordinates are LPS mm as ITK reads them; see the contract for the C-arm frame."
)


def create_app(settings: Settings, *, run_reaper: bool = True) -> FastAPI:
    """The API for ``settings``. Database, broker and store are opened in the lifespan, not here."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.ensure_dirs()
        celery = make_celery(settings)
        declare_queue(celery)  # before migrating: workers start once the schema is there
        # Sync routes and dependencies run on anyio's thread pool: cap it, and give the engine at
        # least that many connections (see service.store.db.make_engine).
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.api_threads
        engine = make_engine(settings.resolved_database_url, pool_size=settings.api_threads + settings.read_threads)
        upgrade(engine)
        app.state.engine = engine
        app.state.reads = ReadPool(engine, settings.read_threads)
        app.state.streams = JobStreams(
            app.state.reads,
            interval_s=min(0.25, settings.heartbeat_interval_s),
            max_per_tenant=settings.sse_max_streams_per_tenant,
            max_duration_s=settings.sse_max_duration_s,
        )
        poller = asyncio.create_task(app.state.streams.run(), name="event-streams")
        app.state.sessionmaker = make_sessionmaker(engine)
        app.state.store = ArtifactStore(settings.data_dir)
        fail_abandoned_uploads(app.state.sessionmaker, app.state.store)  # before the sweep takes their folders
        swept = app.state.store.sweep_staging()  # uploads a killed API process left half-received
        if swept:
            log.warning("removed %d staging folders of uploads whose process died", swept)
        app.state.celery = celery
        app.state.ingests = set()  # respond-async uploads being ingested
        app.state.enqueue = partial(send_run, celery)
        notify = partial(send_callback, celery)
        reaper = (
            Reaper(app.state.sessionmaker, settings, app.state.enqueue, notify, app.state.store) if run_reaper else None
        )
        if reaper:
            reaper.start()
        scp = None
        if settings.dicom_port is not None:
            scp = StorageSCP(
                settings,
                app.state.sessionmaker,
                app.state.store,
                asyncio.get_running_loop(),
                on_study_stable=lambda tenant, study, ae: route_received(app.state, tenant, study, ae),
            )
            scp.start()
        app.state.dicom_scp = scp
        # Everything imported and built so far lives as long as the process: out of the collector's sight,
        # a full (generation 2) collection walks only what requests made since. Measured with gc.callbacks
        # in the API under paced job reads: full collections of 60–131 ms, each a stall of every request
        # in flight (the paced p99 of a job read 64–121 ms against a p50 of 9 ms).
        gc.freeze()
        try:
            yield
        finally:
            if scp:  # off the event loop: a series being stored at this moment needs the loop to finish
                await anyio.to_thread.run_sync(scp.stop)
            if reaper:
                reaper.stopped.set()
            poller.cancel()
            app.state.reads.close()
            engine.dispose()

    # Swagger UI and ReDoc load their scripts from a CDN: offered in development mode only.
    app = FastAPI(
        title="Registrar",
        version="1.0.0",
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url="/docs" if settings.dev else None,
        redoc_url="/redoc" if settings.dev else None,
    )
    app.state.settings = settings
    app.state.started_at = time.time()
    app.state.keyring = KeyRing(settings.key_digests)
    app.state.volumes = VolumeCache()  # loaded volumes of the viewer endpoints, per job
    install_handlers(app)
    app.add_middleware(BodyLimit, max_bytes=settings.max_json_bytes)
    app.add_middleware(SecurityHeaders)
    app.include_router(images.router)
    app.include_router(jobs.router)
    app.include_router(dicomweb.router)
    app.include_router(pacs.router)
    app.include_router(health.router)
    app.include_router(slices.router)
    app.include_router(navigation.router)
    app.include_router(ui.router)
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            app.openapi_schema = add_links(generate())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


#: The lock file (in ``REGISTRAR_DATA_DIR``) that picks the one of several API processes of
#: ``registrar serve`` that runs the reaper and the storage SCP.
SINGLETON_LOCK = "api-singleton.lock"
_held: list[int] = []  # the lock's descriptor, held for the life of the process that won it


def take_singleton(settings: Settings) -> bool:
    """Whether this process now holds the data folder's API lock (an exclusive ``flock``, never waited for).

    The kernel releases it when the holder exits; uvicorn's supervisor starts a replacement process,
    which takes it.
    """
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(settings.data_dir / SINGLETON_LOCK, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return False
    _held.append(fd)
    return True


def app_from_environment() -> FastAPI:
    """One of ``REGISTRAR_API_WORKERS`` API processes (uvicorn's factory): settings from the environment.

    Only the process holding :data:`SINGLETON_LOCK` runs the reaper and the storage SCP (one port, one
    listener); the others serve HTTP only.
    """
    configure_logging()  # uvicorn starts these processes itself, not through service.cli.main
    settings = load_settings()
    singleton = take_singleton(settings)
    if not singleton:
        settings.dicom_port = None
    log.info("API process %d: %s", os.getpid(), "reaper and SCP here" if singleton else "HTTP only")
    return create_app(settings, run_reaper=singleton)

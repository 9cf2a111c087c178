"""One ``Settings`` object, read from ``REGISTRAR_*`` environment variables; the Celery config is built from it."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import sys
from functools import cached_property
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, SecretStr, TypeAdapter, ValidationError, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from worker.imaging.errors import UploadLimits

EMBEDDED_BROKER = "embedded"


#: Shortest API key accepted: 32 characters (e.g. ``secrets.token_urlsafe(32)`` gives 43).
MIN_KEY_LENGTH = 32


def key_digest(key: str) -> bytes:
    """The SHA-256 digest an API key is kept as."""
    return hashlib.sha256(key.encode()).digest()


def _key_digests(api_keys: str) -> dict[bytes, str]:
    """``tenant:key,tenant:key`` -> {digest: tenant}; short keys and a key given to two tenants are refused.

    Messages name the tenant, never the key.
    """
    digests: dict[bytes, str] = {}
    for item in filter(None, (part.strip() for part in api_keys.split(","))):
        tenant, sep, key = item.partition(":")
        if not sep or not tenant or not key:
            msg = f"REGISTRAR_API_KEYS entries must be tenant:key, got an entry for {tenant or '?'!r} without one"
            raise ValueError(msg)
        if len(key) < MIN_KEY_LENGTH:
            msg = f"the API key of tenant {tenant!r} has {len(key)} characters; at least {MIN_KEY_LENGTH} are required"
            raise ValueError(msg)
        digest = key_digest(key)
        if digests.get(digest, tenant) != tenant:
            msg = f"one API key is configured for two tenants ({digests[digest]!r} and {tenant!r})"
            raise ValueError(msg)
        digests[digest] = tenant
    return digests


# --- DICOM and PACS: the shapes of REGISTRAR_PACS_NODES and REGISTRAR_ROUTES -------------------------------------
class PacsNode(BaseModel):
    """A PACS the service talks to: DICOMweb (``dicomweb_url``, preferred) and/or DIMSE (``ae_title``, ``host``,
    ``port``); usable only by the ``tenants`` it lists."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=64)
    tenants: list[str] = Field(min_length=1)
    dicomweb_url: str | None = None
    ae_title: str | None = Field(default=None, min_length=1, max_length=16)
    host: str | None = None
    port: int | None = Field(default=None, ge=1, le=65535)

    @model_validator(mode="after")
    def _reachable(self) -> PacsNode:
        dimse = (self.ae_title, self.host, self.port)
        if any(dimse) and not all(dimse):
            msg = f"PACS node {self.name!r}: DIMSE needs ae_title, host and port together"
            raise ValueError(msg)
        if not self.dicomweb_url and not all(dimse):
            msg = f"PACS node {self.name!r} needs dicomweb_url or ae_title/host/port"
            raise ValueError(msg)
        if self.dicomweb_url and not self.dicomweb_url.startswith(("http://", "https://")):
            msg = f"PACS node {self.name!r}: dicomweb_url must be an http(s) URL"
            raise ValueError(msg)
        return self


class RouteMatch(BaseModel):
    model_config = ConfigDict(extra="forbid")

    modalities: list[str] = Field(min_length=1)
    calling_ae: str | None = None
    study_description_regex: str | None = None


class RouteRule(BaseModel):
    """An automatic job: when a received study is stable and matches, one job per (rule, study)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=64)
    tenant: str = Field(min_length=1)
    match: RouteMatch
    pipeline: str
    params: dict[str, Any] = Field(default_factory=dict)
    export: list[str] | None = None
    callback_url: str | None = None


def _json_list(value: str, model: type[BaseModel], variable: str) -> list[Any]:
    """Parse inline JSON (starting with ``[``) or the JSON file ``value`` names into a list of ``model``."""
    text = value.strip()
    if not text:
        return []
    if not text.startswith("["):
        try:
            text = Path(text).read_text()
        except OSError as exc:
            msg = f"{variable}: cannot read {value!r} ({exc.strerror})"
            raise ValueError(msg) from exc
    try:
        items = TypeAdapter(list[model]).validate_json(text)
    except ValidationError as exc:
        reasons = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        msg = f"{variable} is not a valid list: {reasons}"
        raise ValueError(msg) from None
    names = [item.name for item in items]
    if len(set(names)) != len(names):
        msg = f"{variable}: names must be unique, got {names}"
        raise ValueError(msg)
    return items


# --- end of DICOM and PACS shapes --------------------------------------------------------------------------------


class Settings(BaseSettings):
    """Every setting of the service and its workers; all optional for ``make run``.

    Sizes are bytes, durations seconds. ``api_keys`` is ``tenant:key,tenant:key``.
    """

    model_config = SettingsConfigDict(env_prefix="REGISTRAR_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = 8000
    data_dir: Path = Path("data")
    database_url: str | None = None  # default: SQLite (WAL) in data_dir
    broker_url: str = EMBEDDED_BROKER  # "embedded" = kombu SQLAlchemy transport on SQLite in data_dir
    # Read once, turned into digests by the validator and then cleared: no plaintext key stays here.
    api_keys: SecretStr = SecretStr("")
    dev: bool = False
    secret_key: SecretStr | None = None  # signs callbacks (per-tenant secrets are derived from it)
    metrics_token: SecretStr | None = None  # when set, /metrics wants Authorization: Bearer <token>
    max_json_bytes: int = 1024 * 1024  # request bodies of the JSON routes
    max_active_jobs_per_tenant: int = 100  # queued + running; more is a 429 with Retry-After
    retention_days: float | None = None  # images and finished jobs older than this are purged, files too

    api_workers: int = 1  # API processes of `registrar serve` (one socket; the reaper and SCP run in one of them)
    api_threads: int = 32  # threads serving sync routes; the DB pool holds as many connections
    read_threads: int = 8  # threads of the job reads (GET /v1/jobs[/{id}], event streams); as many more connections
    sse_max_streams_per_tenant: int = 20  # open event streams per tenant and API process; more is a 429
    sse_max_duration_s: float = 600.0  # an event stream ends after this long (the client resumes by Last-Event-ID)
    max_upload_bytes: int = 2 * 1024**3
    max_upload_files: int = 4096
    max_zip_ratio: float = 200.0
    max_voxels: int = 1024**3

    @property
    def upload_limits(self) -> UploadLimits:
        """The bounds every image input is held to: an upload, a received series, a series retrieved from a PACS."""
        return UploadLimits(
            max_files=self.max_upload_files,
            max_total_bytes=self.max_upload_bytes,
            max_zip_ratio=self.max_zip_ratio,
            max_voxels=self.max_voxels,
        )

    job_time_limit_s: int = 1800  # soft: the job fails with a time-limit problem
    job_time_limit_grace_s: int = 60  # then the hard limit: the pool child is killed, the reaper fails the job
    job_max_attempts: int = 3
    heartbeat_interval_s: float = 5.0
    heartbeat_timeout_s: float = 60.0
    requeue_after_s: float = 120.0  # a queued job whose message is this old is enqueued again
    reaper_interval_s: float = 10.0
    worker_concurrency: int = 1
    worker_max_tasks_per_child: int = 20
    # `registrar serve` with its embedded worker: /readyz waits until a worker process has warmed its kernels
    ready_needs_worker: bool = Field(default=False, exclude=True)

    callback_allowed_hosts: str = ""  # comma-separated host or host:port; empty = callbacks refused
    callback_max_attempts: int = 5
    callback_backoff_s: float = 2.0
    callback_timeout_s: float = 10.0

    # --- DICOM and PACS: storage SCP (off unless dicom_port is set) -----------------------------------------------
    dicom_port: int | None = None
    dicom_host: str = "127.0.0.1"
    dicom_ae: str = "REGISTRAR"
    dicom_peers: str = ""  # calling AE titles accepted and the tenant each stores into: AE:tenant,AE:tenant
    dicom_stable_s: float = 5.0  # a received series becomes an image once no instance arrived for this long

    @cached_property
    def dicom_peer_tenants(self) -> dict[str, str]:
        """``{calling AE title: tenant}`` from ``dicom_peers``."""
        peers: dict[str, str] = {}
        for item in filter(None, (part.strip() for part in self.dicom_peers.split(","))):
            ae, sep, tenant = item.rpartition(":")
            if not sep or not ae.strip() or not tenant.strip() or len(ae.strip()) > 16:
                msg = f"REGISTRAR_DICOM_PEERS entries must be AE:tenant (AE title at most 16 characters), got {item!r}"
                raise ValueError(msg)
            peers[ae.strip()] = tenant.strip()
        return peers

    pacs_timeout_s: float = 120.0  # one STOW-RS request or C-STORE association to a PACS node
    pacs_query_timeout_s: float = 10.0  # one QIDO-RS / C-FIND query made while a job is created (else 504)
    pacs_nodes: str = (
        ""  # inline JSON or a path to a JSON file: [{name, tenants, dicomweb_url?, ae_title?, host?, port?}]
    )
    routes: str = (
        ""  # inline JSON or a path: [{name, tenant, match: {modalities, calling_ae?, study_description_regex?},
    )
    #                   pipeline, params, export?, callback_url?}]

    @cached_property
    def pacs_node_list(self) -> list[PacsNode]:
        return _json_list(self.pacs_nodes, PacsNode, "REGISTRAR_PACS_NODES")

    @cached_property
    def route_list(self) -> list[RouteRule]:
        return _json_list(self.routes, RouteRule, "REGISTRAR_ROUTES")

    def pacs_node(self, name: str, tenant: str) -> PacsNode | None:
        """The node ``name`` if ``tenant`` may use it (else ``None``: unknown and forbidden look the same)."""
        return next((n for n in self.pacs_node_list if n.name == name and tenant in n.tenants), None)

    # --- end of DICOM and PACS ----------------------------------------------------------------------------------

    dev_key: str = Field(default_factory=lambda: secrets.token_urlsafe(32), exclude=True)
    _key_digests: dict[bytes, str] = PrivateAttr(default_factory=dict)

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.api_keys.get_secret_value():
            self._key_digests = _key_digests(self.api_keys.get_secret_value())
            self.api_keys = SecretStr("")
        elif self.dev and not self._key_digests:
            self._key_digests = {key_digest(self.dev_key): "dev"}
        if not self.dev and not self.key_digests:
            msg = "no API keys configured (REGISTRAR_API_KEYS=tenant:key,…); set REGISTRAR_DEV=1 for development mode"
            raise ValueError(msg)
        if not self.dev and (self.secret_key is None or not self.secret_key.get_secret_value()):
            msg = "REGISTRAR_SECRET_KEY must be set outside development mode (it signs job callbacks)"
            raise ValueError(msg)
        _ = self.pacs_node_list, self.route_list  # refuse malformed PACS nodes and routes at start
        if self.dicom_port is not None and not self.dicom_peer_tenants:
            msg = "REGISTRAR_DICOM_PORT is set but REGISTRAR_DICOM_PEERS lists no calling AE titles (AE:tenant,…)"
            raise ValueError(msg)
        for name in ("api_workers", "api_threads", "read_threads", "sse_max_streams_per_tenant"):
            if getattr(self, name) < 1:
                msg = f"REGISTRAR_{name.upper()} must be at least 1, got {getattr(self, name)}"
                raise ValueError(msg)
        if self.sse_max_duration_s <= 0:
            msg = f"REGISTRAR_SSE_MAX_DURATION_S must be positive, got {self.sse_max_duration_s}"
            raise ValueError(msg)
        if self.job_max_attempts < 1:
            msg = f"job_max_attempts must be at least 1, got {self.job_max_attempts}"
            raise ValueError(msg)
        return self

    @property
    def key_digests(self) -> dict[bytes, str]:
        """SHA-256 digest of each API key -> its tenant (with no keys in development mode: the dev key)."""
        return self._key_digests

    @property
    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'registrar.db').resolve()}"

    @property
    def embedded_broker(self) -> bool:
        return self.broker_url == EMBEDDED_BROKER

    @property
    def resolved_broker_url(self) -> str:
        if self.embedded_broker:
            return f"sqla+sqlite:///{(self.data_dir / 'broker.db').resolve()}"
        return self.broker_url

    @property
    def allowed_callback_hosts(self) -> frozenset[str]:
        return frozenset(h.strip().lower() for h in self.callback_allowed_hosts.split(",") if h.strip())

    def callback_secret(self, tenant: str) -> str:
        """The tenant's callback signing secret: HMAC-SHA256(secret_key, tenant), hex."""
        key = (self.secret_key.get_secret_value() if self.secret_key else self.dev_key).encode()
        return hmac.new(key, tenant.encode(), hashlib.sha256).hexdigest()

    def celery_config(self) -> dict[str, Any]:
        """Celery settings: JSON only, late acks, one task at a time per process, hard limit, recycling."""
        transport_options: dict[str, Any] = {}
        if self.resolved_broker_url.startswith(("redis://", "rediss://")):
            # A task whose worker died is redelivered after visibility_timeout: keep it above the hard limit.
            transport_options["visibility_timeout"] = self.job_hard_time_limit_s + 600
        return {
            "broker_url": self.resolved_broker_url,
            "broker_transport_options": transport_options,
            "broker_connection_retry_on_startup": True,
            "task_serializer": "json",
            "accept_content": ["json"],
            "task_ignore_result": True,
            "task_acks_late": True,
            "task_reject_on_worker_lost": True,
            "worker_prefetch_multiplier": 1,
            "task_soft_time_limit": self.job_time_limit_s,
            "task_time_limit": self.job_hard_time_limit_s,
            "worker_max_tasks_per_child": self.worker_max_tasks_per_child,
            # A pool child warms every numba kernel before it takes a job (seconds from the cache, up to a
            # minute compiling into an empty one): Celery must not take that for a hung child.
            "worker_proc_alive_timeout": 600,
            "worker_concurrency": self.worker_concurrency,
            "worker_hijack_root_logger": False,
            "task_default_queue": "registrar",
        }

    @property
    def job_hard_time_limit_s(self) -> int:
        """Seconds after which Celery kills a job's pool child: the soft limit plus its grace."""
        return self.job_time_limit_s + self.job_time_limit_grace_s

    @property
    def workers_dir(self) -> Path:
        """Where each worker process leaves ``<host>-<pid>.ready`` once its numba kernels are warm."""
        return self.data_dir / "workers"

    def ensure_dirs(self) -> None:
        for sub in ("images", "artifacts", "staging", "work", "workers"):
            (self.data_dir / sub).mkdir(parents=True, exist_ok=True)


def load_settings() -> Settings:
    """The process's settings from the environment; a bad setting exits with its reason (no traceback)."""
    try:
        return Settings()
    except ValidationError as exc:
        messages = "; ".join(err["msg"].removeprefix("Value error, ") for err in exc.errors())
        sys.exit(f"registrar: refusing to start: {messages}")

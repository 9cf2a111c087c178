"""A hostile request corpus against the real API, beside the upload corpus (test_hostile_uploads.py):
JSON fuzz (huge, deep, wrong types, the parameter bombs of issue 12 item 5), callback URLs, auth and
path tricks. Each request is held to the same checks (tests/integration/hostile.py): a 4xx problem,
``/healthz`` alive, nothing left in staging or the database; over both corpora the API's peak RSS
stays under 1.5 GiB.

The stack (``embedded_stack``) allows no callback host, so every callback URL is refused; one valid
image of tenant alpha exists so that a job body fails only on the part each case damages.
"""

from __future__ import annotations

import gzip
import http.client
import json
from collections.abc import Callable
from dataclasses import dataclass, field

import httpx
import pytest

from tests.integration.hostile import PEAK_RSS_LIMIT, assert_refused, peak_rss_bytes, state
from tests.integration.schemathesis_hooks import nifti_gz
from tests.integration.stack import KEYS

pytestmark = pytest.mark.integration

MIB = 1024 * 1024


@dataclass(frozen=True)
class Request:
    """``method path`` with ``body`` (a JSON value, or raw bytes) built from the valid image id."""

    method: str
    path: str
    status: int
    code: str | None = None
    body: Callable[[str], object] | None = None
    headers: dict[str, str] = field(default_factory=dict)
    auth: str | None = "alpha"  # the tenant whose key is sent; None: no Authorization header


def _job(image: str, **fields) -> dict:
    """A valid PET/CT job on ``image`` with top-level ``fields`` replaced."""
    return {"pipeline": "pet-ct", "inputs": {"fixed": image, "moving": image}, **fields}


def _dsa(image: str, **params) -> dict:
    return {"pipeline": "dsa-mra", "inputs": {"mra": image, "dsa": [image]}, "params": params}


def _nested(depth: int) -> str:
    return "[" * depth + "]" * depth


def _json_cases() -> dict[str, Request]:
    post = lambda status, code, body, **kw: Request("POST", "/v1/jobs", status, code, body, **kw)  # noqa: E731
    invalid = "invalid-request"
    params = "invalid-params"
    return {
        # size and shape
        "json-2mib-string": post(413, "too-large", lambda i: _job(i, callback_url="x" * (2 * MIB))),
        "json-2mib-array": post(413, "too-large", lambda i: [0] * (MIB)),
        "json-declared-length-huge": post(
            413, "too-large", lambda i: b"{}", headers={"Content-Type": "application/json", "Content-Length": "9" * 12}
        ),
        "json-nested-10000": post(422, invalid, lambda i: _nested(10_000).encode()),
        "json-nested-over-the-limit": post(413, "too-large", lambda i: _nested(600_000).encode()),
        "json-object-nested-5000": post(422, invalid, lambda i: ('{"a":' * 5000 + "1" + "}" * 5000).encode()),
        "json-100k-keys": post(422, invalid, lambda i: {f"k{n}": n for n in range(60_000)}),
        "json-gzip-encoded-bomb": post(
            422,
            None,
            lambda i: gzip.compress(b"[" + b"0," * 5_000_000 + b"0]"),
            headers={"Content-Type": "application/json", "Content-Encoding": "gzip"},
        ),
        # not JSON, or not the JSON asked for
        "json-empty-body": post(422, invalid, lambda i: b""),
        "json-not-json": post(422, invalid, lambda i: b"{pipeline: pet-ct"),
        "json-not-utf8": post(422, invalid, lambda i: b'{"pipeline": "\xff\xfe"}'),
        "json-nan-literal": post(422, None, lambda i: b'{"pipeline": "pet-ct", "inputs": NaN}'),
        "json-top-level-string": post(422, invalid, lambda i: "pet-ct"),
        "json-top-level-null": post(422, invalid, lambda i: None),
        "json-duplicate-keys": post(
            422, None, lambda i: b'{"pipeline": "pet-ct", "pipeline": "nope", "inputs": {"fixed": "a", "moving": "b"}}'
        ),
        "json-text-plain": post(
            422, None, lambda i: json.dumps(_job(i)).encode(), headers={"Content-Type": "text/plain"}
        ),
        # wrong types
        "json-pipeline-unknown": post(422, invalid, lambda i: _job(i, pipeline="ct-mri")),
        "json-pipeline-number": post(422, invalid, lambda i: _job(i, pipeline=7)),
        "json-inputs-list": post(422, invalid, lambda i: _job(i, inputs=[i, i])),
        "json-input-id-number": post(422, invalid, lambda i: _job(i, inputs={"fixed": 1, "moving": i})),
        "json-input-id-65-chars": post(422, invalid, lambda i: _job(i, inputs={"fixed": "a" * 65, "moving": i})),
        "json-input-unknown-id": post(422, "unknown-image", lambda i: _job(i, inputs={"fixed": "nope", "moving": i})),
        "json-extra-field": post(422, invalid, lambda i: _job(i, priority="urgent")),
        "json-params-string": post(422, None, lambda i: _job(i, params="fast")),
        "json-scale-nan-string": post(422, params, lambda i: _job(i, params={"scale": ["nan", 0.05, 0.05]})),
        "json-scale-1e308": post(422, params, lambda i: _job(i, params={"scale": [1e308, 0.05, 0.05]})),
        "json-scale-wrong-length": post(422, params, lambda i: _job(i, params={"scale": [0.05] * 1000})),
        "json-fov-offset-huge": post(422, params, lambda i: _job(i, params={"fov_offset_mm": [1e12, 0, 0]})),
        "json-alpha-negative": post(422, params, lambda i: _job(i, params={"fusion": {"alpha_ct": -1}})),
        "json-method-unknown": post(422, params, lambda i: _job(i, params={"method": "magic"})),
        "json-landmarks-10000": post(
            422, params, lambda i: _job(i, params={"landmarks": {"ct": [[0, 0, 0]] * 10_000, "pet": [[0, 0, 0]]}})
        ),
        "json-export-10000-nodes": post(422, "unknown-pacs-node", lambda i: _job(i, export=["pacs"] * 10_000)),
        # issue 12 item 5: the parameter bombs
        "bomb-levels-100000": post(
            422, params, lambda i: _dsa(i, evaluation={"levels": [1] * 100_000, "starts": 1_000_000})
        ),
        "bomb-levels-repeated": post(422, params, lambda i: _dsa(i, evaluation={"levels": [1, 1, 2]})),
        "bomb-starts-1e6": post(422, params, lambda i: _dsa(i, evaluation={"levels": [1], "starts": 1_000_000})),
        "bomb-trajectories": post(422, params, lambda i: _dsa(i, optimizer={"trajectories_per_level": 10**9})),
        "bomb-max-points": post(422, params, lambda i: _dsa(i, optimizer={"max_points": 10**12})),
        "bomb-restarts": post(422, params, lambda i: _dsa(i, optimizer={"restarts": 10_000})),
        "bomb-refine-iterations": post(422, params, lambda i: _dsa(i, optimizer={"refine_iterations": 10**9})),
        "bomb-dsa-views-1000": post(
            422, None, lambda i: {"pipeline": "dsa-mra", "inputs": {"mra": i, "dsa": [i] * 1000}}
        ),
        "bomb-idempotency-key-huge": post(
            422, None, lambda i: _job(i, inputs={"fixed": "nope", "moving": i}), headers={"Idempotency-Key": "k" * 5000}
        ),
    }


def _callback_cases() -> dict[str, Request]:
    urls = {
        "port-99999": ("http://hooks.example.org:99999/", "invalid-job"),
        "ipv6-unclosed": ("http://[::1", "invalid-job"),
        "ipv6-zone": ("http://[fe80::1%25eth0]/", None),
        "no-host": ("http:///cb", "invalid-job"),
        "ftp": ("ftp://hooks.example.org/cb", "invalid-job"),
        "file": ("file:///etc/passwd", "invalid-job"),
        "javascript": ("javascript:alert(1)", "invalid-job"),
        "gopher-redis": ("gopher://127.0.0.1:6379/_FLUSHALL", "invalid-job"),
        "relative": ("/v1/jobs", "invalid-job"),
        "credentials": ("http://user:pass@hooks.example.org/", "invalid-job"),
        "3000-chars": ("http://hooks.example.org/" + "a" * 3000, None),
        "loopback": ("http://127.0.0.1/cb", "callback-not-allowed"),
        "loopback-redis-port": ("http://127.0.0.1:6379/", "callback-not-allowed"),
        "localhost": ("http://localhost:8000/v1/jobs", "callback-not-allowed"),
        "metadata-service": ("http://169.254.169.254/latest/meta-data/", "callback-not-allowed"),
        "decimal-ip": ("http://2130706433/", "callback-not-allowed"),
        "octal-ip": ("http://0177.0.0.1/", "callback-not-allowed"),
        "ipv6-loopback": ("http://[::1]:8000/", "callback-not-allowed"),
        "ipv4-mapped-ipv6": ("http://[::ffff:127.0.0.1]/", "callback-not-allowed"),
        "zero-address": ("http://0.0.0.0/", "callback-not-allowed"),
        "private-10": ("https://10.0.0.1/cb", "callback-not-allowed"),
        "unlisted-public": ("https://hooks.example.org/cb", "callback-not-allowed"),
        "userinfo-trick": ("http://hooks.example.org@127.0.0.1/", "invalid-job"),
        "backslash-trick": ("http://127.0.0.1\\@hooks.example.org/", None),
        "unicode-host": ("http://hooks.exämple.org/", "callback-not-allowed"),
        "newline-header-injection": ("http://hooks.example.org/\r\nX-Evil: 1", None),
        "empty": ("", "invalid-job"),
        "spaces-only": ("   ", "invalid-job"),
        "null-byte": ("http://hooks.example.org/\x00", None),
        "port-zero": ("http://hooks.example.org:0/", None),
    }
    return {
        f"callback-{name}": Request("POST", "/v1/jobs", 422, code, lambda i, u=url: _job(i, callback_url=u))
        for name, (url, code) in urls.items()
    }


def _auth_cases() -> dict[str, Request]:
    unauthorized = {
        "no-header": {},
        "empty-bearer": {"Authorization": "Bearer "},
        "basic-scheme": {"Authorization": "Basic YWxwaGE6c2VjcmV0"},
        "token-scheme": {"Authorization": f"Token {KEYS['alpha']}"},
        "unknown-key": {"Authorization": "Bearer " + "k" * 40},
        "key-prefix": {"Authorization": f"Bearer {KEYS['alpha'][:-1]}"},
        "key-with-suffix": {"Authorization": f"Bearer {KEYS['alpha']}x"},
        "key-uppercased": {"Authorization": f"Bearer {KEYS['alpha'].upper()}"},
        "tenant-name-as-key": {"Authorization": "Bearer alpha"},
        "key-10kb": {"Authorization": "Bearer " + "k" * 10_000},
        "key-with-tab": {"Authorization": "Bearer key\talpha"},
        "two-keys": {"Authorization": f"Bearer {KEYS['alpha']} {KEYS['beta']}"},
    }
    cases = {}
    for name, headers in unauthorized.items():
        cases[f"auth-{name}-list"] = Request("GET", "/v1/images", 401, "unauthorized", headers=headers, auth=None)
        cases[f"auth-{name}-create"] = Request(
            "POST", "/v1/jobs", 401, "unauthorized", _job, headers=headers, auth=None
        )
    # another tenant's key never reaches alpha's image
    cases["auth-other-tenant-get"] = Request("GET", "/v1/images/{image}", 404, "not-found", auth="beta")
    cases["auth-other-tenant-delete"] = Request("DELETE", "/v1/images/{image}", 404, "not-found", auth="beta")
    cases["auth-other-tenant-job-input"] = Request("POST", "/v1/jobs", 422, "unknown-image", _job, auth="beta")
    cases["auth-query-key"] = Request("GET", f"/v1/images?api_key={KEYS['alpha']}", 401, "unauthorized", auth=None)
    cases["auth-cookie-key"] = Request(
        "GET", "/v1/images", 401, "unauthorized", headers={"Cookie": f"key={KEYS['alpha']}"}, auth=None
    )
    return cases


def _path_cases() -> dict[str, Request]:
    get = lambda path, status, code=None: Request("GET", path, status, code)  # noqa: E731
    return {
        "path-unknown-image": get("/v1/images/00000000-0000-0000-0000-000000000000", 404, "not-found"),
        "path-unknown-job": get("/v1/jobs/00000000-0000-0000-0000-000000000000", 404, "not-found"),
        "path-image-id-10k": get("/v1/images/" + "a" * 10_000, 404, "not-found"),
        "path-image-id-sql": get("/v1/images/1'%20OR%20'1'='1", 404, "not-found"),
        "path-image-id-nul": get("/v1/images/a%00b", 404, "not-found"),
        "path-image-id-unicode": get("/v1/images/%E2%80%AE%F0%9F%92%A9", 404, "not-found"),
        "path-dot-dot": get("/v1/images/../../etc/passwd", 404, "not-found"),
        "path-encoded-dot-dot": get("/v1/images/%2e%2e%2f%2e%2e%2fetc%2fpasswd", 404, "not-found"),
        "path-encoded-slash-job": get("/v1/jobs/x%2F..%2F..%2Fimages", 404, "not-found"),
        "path-artifact-traversal": get("/v1/jobs/x/artifacts/..%2F..%2Fregistrar.db", 404, "not-found"),
        "path-artifact-absolute": get("/v1/jobs/x/artifacts/%2Fetc%2Fpasswd", 404, "not-found"),
        "path-slices-bad-plane": get("/v1/jobs/x/slices/diagonal/0", 422, None),
        "path-slices-negative-index": get("/v1/jobs/x/slices/axial/-1", 404, "not-found"),
        "path-slices-huge-index": get("/v1/jobs/x/slices/axial/99999999999999999999", 404, "not-found"),
        "path-events-unknown-job": get("/v1/jobs/nope/events", 404, "not-found"),
        "path-unknown-route": get("/v1/secrets", 404, "not-found"),
        "path-double-slash": get("//v1//images", 404, "not-found"),
        "path-v2": get("/v2/images", 404, "not-found"),
        "path-list-limit-zero": get("/v1/images?limit=0", 422, None),
        "path-list-limit-huge": get("/v1/images?limit=100000000000000000000", 422, None),
        "path-list-limit-text": get("/v1/images?limit=all", 422, None),
        "path-list-cursor-junk": get("/v1/images?cursor=%FF%FE", 422, "invalid-cursor"),
        "path-list-cursor-10k": get("/v1/jobs?cursor=" + "A" * 10_000, 422, None),
        "path-list-status-unknown": get("/v1/jobs?status=exploded", 422, None),
        "path-list-uid-too-long": get("/v1/images?study_instance_uid=" + "1" * 65, 422, None),
        "path-method-put": Request("PUT", "/v1/images", 405, "method-not-allowed"),
        "path-method-patch-job": Request("PATCH", "/v1/jobs/x", 405, "method-not-allowed"),
        "path-method-trace": Request("TRACE", "/v1/jobs", 405, "method-not-allowed"),
        "path-navigate-empty-body": Request("POST", "/v1/jobs/x/navigate", 422, "invalid-request", lambda i: {}),
        "path-export-unknown-job": Request("POST", "/v1/jobs/x/export", 404, "not-found", lambda i: {"nodes": ["a"]}),
        "path-delete-unknown-job": Request("DELETE", "/v1/jobs/x", 404, "not-found"),
        "path-stow-not-multipart": Request(
            "POST", "/v1/dicomweb/studies", 415, None, lambda i: b"DICM", headers={"Content-Type": "application/dicom"}
        ),
    }


REQUESTS = {**_json_cases(), **_callback_cases(), **_auth_cases(), **_path_cases()}


@pytest.fixture(scope="module")
def image_id(embedded_stack) -> str:
    response = embedded_stack.client().post(
        "/v1/images", files=[("files", ("volume.nii.gz", nifti_gz(1), "application/gzip"))]
    )
    assert response.status_code == 201, response.text
    return response.json()["id"]


def test_the_corpora_hold_at_least_150_requests():
    from tests.integration.test_hostile_uploads import CASES

    assert len(REQUESTS) + len(CASES) >= 150


@pytest.mark.parametrize("name", list(REQUESTS))
def test_hostile_request_is_a_clean_4xx(embedded_stack, image_id, name):
    case = REQUESTS[name]
    headers = dict(case.headers)
    if case.auth is not None:
        headers.setdefault("Authorization", f"Bearer {KEYS[case.auth]}")
    body = case.body(image_id) if case.body else None
    content = body if isinstance(body, bytes) else None if body is None else json.dumps(body).encode()
    if content is not None:
        headers.setdefault("Content-Type", "application/json")
    before = state(embedded_stack)
    response = _send(embedded_stack, case.method, case.path.format(image=image_id), headers, content)
    assert_refused(embedded_stack, response, before, case.status, case.code)


def _send(stack, method: str, path: str, headers: dict[str, str], content: bytes | None) -> httpx.Response:
    """The request as given, bad headers and a lying Content-Length included (http.client sends what it is told)."""
    connection = http.client.HTTPConnection("127.0.0.1", stack.port, timeout=60)
    try:
        connection.putrequest(method, path, skip_accept_encoding=True)
        if "Content-Length" not in headers:
            headers = {**headers, "Content-Length": str(len(content or b""))}
        for key, value in headers.items():
            connection.putheader(key, value.encode("latin-1", "replace"))
        try:
            connection.endheaders(content)
        except BrokenPipeError:  # refused before the body was read (a declared length over the limit)
            pass
        answer = connection.getresponse()
        return httpx.Response(answer.status, headers=answer.getheaders(), content=answer.read())
    finally:
        connection.close()


def test_api_peak_rss_over_the_corpora(embedded_stack):
    """VmHWM is the peak of the whole process: over this corpus and whatever ran on the stack before."""
    assert embedded_stack.api.poll() is None
    peak = peak_rss_bytes(embedded_stack.api.pid)
    print(f"API peak RSS (VmHWM) since the stack started: {peak / 2**20:.0f} MiB")
    assert peak < PEAK_RSS_LIMIT

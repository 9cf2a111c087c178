"""Why talking to a PACS node failed, as problems: one wording for the API's queries and the worker's retrievals.

``502 pacs-unreachable``: nothing listens, the connection broke, the association was rejected or the
node answered with an error. ``504 pacs-timeout``: the node did not answer within the time allowed.
"""

from __future__ import annotations

import socket

import httpx

from service.config import PacsNode
from service.problems import ProblemError


def unreachable(node: PacsNode, how: str, reason: str) -> ProblemError:
    return ProblemError(502, "pacs-unreachable", f"PACS node {node.name!r} failed ({how}): {reason}")


def timed_out(node: PacsNode, how: str, timeout_s: float) -> ProblemError:
    return ProblemError(504, "pacs-timeout", f"PACS node {node.name!r} did not answer {how} within {timeout_s:g} s")


def http_problem(node: PacsNode, how: str, exc: httpx.HTTPError, timeout_s: float) -> ProblemError:
    """A failed DICOMweb request: a timeout is 504, any other transport error 502."""
    if isinstance(exc, httpx.TimeoutException):
        return timed_out(node, how, timeout_s)
    return unreachable(node, how, type(exc).__name__)


def association_problem(node: PacsNode, how: str, *, rejected: bool, timeout_s: float) -> ProblemError:
    """Why an association with the node was not established: rejected or nothing listening (502), or no answer
    (504). A second, bare TCP connection tells the last two apart (pynetdicom does not say)."""
    if rejected:
        return unreachable(node, how, f"{node.ae_title} rejected the association")
    try:
        with socket.create_connection((str(node.host), int(node.port or 0)), timeout=timeout_s):
            pass
    except TimeoutError:
        return timed_out(node, how, timeout_s)
    except OSError as exc:
        return unreachable(node, how, exc.strerror or type(exc).__name__)
    return timed_out(node, how, timeout_s)  # it listens but did not answer the association request in time

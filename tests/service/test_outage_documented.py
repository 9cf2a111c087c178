"""Every operation that reads or writes the database documents the 503 problem it answers in an outage."""

import json

from service.cli import openapi_document

# operations that never touch the database: liveness, metrics and the PACS node list (configuration only)
WITHOUT_DATABASE = {("get", "/healthz"), ("get", "/metrics"), ("get", "/v1/pacs")}


def test_every_database_backed_operation_declares_the_503_problem():
    document = json.loads(openapi_document())
    missing = [
        (method, path)
        for path, operations in document["paths"].items()
        for method, operation in operations.items()
        if (method, path) not in WITHOUT_DATABASE
        and "application/problem+json" not in operation["responses"].get("503", {}).get("content", {})
    ]
    assert not missing

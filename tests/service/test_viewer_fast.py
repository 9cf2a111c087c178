"""The viewer's page and endpoints in-process (no worker): headers of the static files, problems for wrong jobs."""

from __future__ import annotations

import pytest

from service.api.routes.ui import UI_DIR


def test_the_page_carries_a_strict_policy_and_no_cookie(app_client):
    page = app_client.get("/ui/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    csp = page.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "script-src 'self'" in csp and "unsafe-inline" not in csp
    assert "img-src 'self' blob:" in csp and "frame-ancestors 'none'" in csp
    assert page.headers["x-content-type-options"] == "nosniff"
    assert "set-cookie" not in page.headers
    assert '<script type="module" src="app.js"></script>' in page.text
    assert app_client.get("/ui", follow_redirects=False).headers["location"] == "/ui/"


@pytest.mark.parametrize(
    "name", sorted(p.name for p in UI_DIR.iterdir() if p.suffix in (".js", ".css", ".html", ".svg"))
)
def test_every_shipped_file_is_served_with_its_type_and_loads_nothing_from_elsewhere(app_client, name):
    response = app_client.get(f"/ui/{name}")
    assert response.status_code == 200
    expected = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".svg": "image/svg+xml"}
    assert response.headers["content-type"].startswith(expected[name[name.rindex(".") :]])
    assert response.headers["content-security-policy"].startswith("default-src 'self'")
    assert "http://" not in response.text.replace("http://www.w3.org/2000/svg", "") and "https://" not in response.text
    assert "document.cookie" not in response.text and "localStorage" not in response.text
    assert "innerHTML" not in response.text and "eval(" not in response.text


@pytest.mark.parametrize(
    "path", ["/ui/../service/main.py", "/ui/%2e%2e/main.py", "/ui/nothing.js", "/ui/ui.py", "/ui/sub/app.js"]
)
def test_nothing_else_is_served_under_ui(app_client, path):
    assert app_client.get(path).status_code == 404


def test_viewer_endpoints_answer_problems_for_unknown_jobs(app_client):
    for response in (
        app_client.get("/v1/jobs/nope/slices"),
        app_client.get("/v1/jobs/nope/slices/axial/0"),
        app_client.post("/v1/jobs/nope/navigate", json={"view": 0, "point_px": [1, 2]}),
    ):
        assert response.status_code == 404
        assert response.headers["content-type"].startswith("application/problem+json")
    assert app_client.get("/v1/jobs/nope/slices/oblique/0").status_code == 422
    bad = app_client.post(
        "/v1/jobs/nope/navigate",
        content='{"view": 0, "point_px": [1, NaN]}',
        headers={"Content-Type": "application/json"},
    )
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"].startswith("point_px")

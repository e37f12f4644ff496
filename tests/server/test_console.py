"""The fleet console (``/console``) in a real headless browser: Debian's chromium, driven by Playwright
through its executable path, against a live server on loopback.

Each page with and without a key, the descriptor plot and its overlay, an admin activating a library
and a vehicle key refused. ``VERTIAKD_CONSOLE_SCREENSHOTS=DIR`` keeps a screenshot of each page there.
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from server.routes.console import SECURITY_HEADERS
from tests.fleet_server_fixtures import Fleet, make_test_log, post_prior

sync_api = pytest.importorskip(
    "playwright.sync_api", reason="the console tests need playwright (the dev extra)"
)

CHROMIUM = os.environ.get("VERTIAKD_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="no chromium on PATH (apt-get install chromium, or set VERTIAKD_CHROMIUM)"
)
SHOTS = os.environ.get("VERTIAKD_CONSOLE_SCREENSHOTS")
PAGES = ("/console", "/console/descriptors", "/console/priors", "/console/libraries")
TIMEOUT_MS = 20_000


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        # Root in a container has no user namespace for chromium's sandbox.
        launched = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield launched
        launched.close()


@pytest.fixture
def console(make_fleet: Any) -> Fleet:
    """A fleet on a socket with two vehicles (one bound to the vehicle key, the other a named platform),
    three priors and a second, inactive library."""
    fleet = make_fleet(socket=True)
    fleet.registry.publish_library(fleet.bundles[1], activate=False)
    with fleet.client("vehicle") as client:
        for vehicle, config, platform in (
            ("rover-1", [1.3, 0.7, 1.2], None),
            ("rover-2", [0.8, 0.9, 0.9], "trailer"),
        ):
            body = {
                "id": vehicle,
                "name": f"Rover {vehicle[-1]}",
                "configuration": dict(
                    zip(("mass_scale", "tire_friction", "spring_scale"), config, strict=True)
                ),
                "platform": platform,
            }
            assert client.post("/v1/vehicles", json=body).status_code == 201
        for seed, vehicle in ((1, "rover-1"), (2, "rover-1"), (3, "rover-2")):
            response = post_prior(client, make_test_log(600, seed=seed), vehicle_id=vehicle)
            assert response.status_code == 201, response.text
    return fleet


class Console:
    """One browser tab on the console, recording every request it sends."""

    def __init__(self, browser: Any, fleet: Fleet):
        self.context = browser.new_context(viewport={"width": 1280, "height": 900})
        self.page = self.context.new_page()
        self.page.set_default_timeout(TIMEOUT_MS)
        self.fleet = fleet
        self.requests: list[Any] = []
        self.errors: list[str] = []
        self.page.on("request", self.requests.append)
        self.page.on("pageerror", lambda exc: self.errors.append(str(exc)))
        self.page.on("console", self._console)
        self.page.on("response", self._response)

    def _console(self, message: Any) -> None:
        # An API refusal the page shows is a failed load to the browser, not an error of the page: those
        # count only off /v1 (see _response). A CSP violation and a script error count.
        if message.type == "error" and not message.text.startswith("Failed to load resource"):
            self.errors.append(message.text)

    def _response(self, response: Any) -> None:
        if response.status >= 400 and "/v1/" not in response.url:
            self.errors.append(f"{response.status} for {response.url}")

    def open(self, path: str) -> Any:
        self.page.goto(self.fleet.url + path)
        self.page.wait_for_load_state("networkidle")
        return self.page

    def use_key(self, role: str) -> None:
        self.page.fill("#api-key", self.fleet.keys[role])
        with self.page.expect_navigation():
            self.page.click("#key-use")
        self.page.wait_for_load_state("networkidle")

    def api_requests(self) -> list[Any]:
        return [r for r in self.requests if "/v1/" in r.url]

    def shot(self, name: str) -> None:
        if SHOTS:
            Path(SHOTS).mkdir(parents=True, exist_ok=True)
            self.page.screenshot(path=str(Path(SHOTS) / f"{name}.png"), full_page=True)

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def tab(browser: Any, console: Fleet) -> Iterator[Console]:
    opened = Console(browser, console)
    yield opened
    opened.close()
    assert not opened.errors, opened.errors  # no script error, CSP violation or missing file


def test_pages_and_their_files_carry_the_security_headers(console):
    with console.client(None) as client:
        for path in (*PAGES, "/console/vehicles/rover-1", "/console/static/console.js"):
            response = client.get(path)
            assert response.status_code == 200, path
            for name, value in SECURITY_HEADERS.items():
                assert response.headers[name] == value
        # An id that is not one is refused before any page is drawn with it.
        assert client.get("/console/vehicles/%3Cscript%3E").status_code == 422
        assert client.get("/console/static/..%2Ftemplates%2Fbase.html").status_code == 404


@pytest.mark.parametrize("path", [*PAGES, "/console/vehicles/rover-1"])
def test_without_a_key_a_page_asks_for_one_and_shows_nothing(tab, path):
    page = tab.open(path)
    assert page.is_visible("#need-key") and not page.is_visible("#content")
    assert tab.api_requests() == []  # nothing asked of the API, so nothing private on the page
    assert "rover" not in page.inner_text("main")


def test_a_bad_key_is_named_as_refused(tab):
    page = tab.open("/console")
    page.fill("#api-key", "vk_not-a-key")
    with page.expect_navigation():
        page.click("#key-use")
    page.wait_for_selector("#error:not([hidden])")
    assert "does not accept this key (401" in page.inner_text("#error")
    assert not page.is_visible("#content")


def test_the_key_goes_only_in_the_header(tab):
    tab.open("/console")
    tab.use_key("operator")
    key = tab.fleet.keys["operator"]
    sent = tab.api_requests()
    assert sent and all(key not in r.url for r in tab.requests)
    assert all(r.headers.get("x-api-key") == key for r in sent)
    tab.page.click("#key-forget")
    tab.page.wait_for_selector("#need-key:not([hidden])")
    assert tab.page.evaluate("() => sessionStorage.length") == 0


def test_the_fleet_page_lists_each_vehicle_with_its_priors(tab):
    tab.open("/console")
    tab.use_key("operator")
    rows = tab.page.locator("#vehicles tbody tr")
    assert rows.count() == 2
    first = rows.nth(0).inner_text()
    assert "rover-1" in first and "1.3" in first and "\t2\t" in first  # two priors
    assert rows.nth(0).locator("svg.sparkline circle").count() == 2  # on the fleet's time axis
    assert rows.nth(1).locator("svg.sparkline circle").count() == 1
    assert "\ttrailer\t" in rows.nth(1).inner_text() and "\t–\t" in first  # platforms, where named
    tab.shot("fleet")
    rows.nth(0).locator("a").first.click()
    tab.page.wait_for_selector("#vehicle-priors tbody tr")
    assert tab.page.locator("#vehicle-priors tbody tr").count() == 2
    assert tab.page.locator("#ood-plot svg circle").count() == 2  # one point per scored prior
    assert "Rover 1 (rover-1)" in tab.page.inner_text("#vehicle-name")
    tab.shot("vehicle")


def test_a_vehicle_key_sees_only_its_own_vehicles(tab, console):
    with console.client("admin") as admin:
        body = {"id": "other", "name": "Someone else's", "configuration": None}
        assert admin.post("/v1/vehicles", json=body).status_code == 201
    tab.open("/console")
    tab.use_key("vehicle")
    text = tab.page.inner_text("#vehicles")
    assert "rover-1" in text and "other" not in text
    tab.open("/console/vehicles/other")
    tab.page.wait_for_selector("#error:not([hidden])")
    assert "404" in tab.page.inner_text("#error") and not tab.page.is_visible("#content")


def test_the_descriptor_plot_draws_every_window_and_a_vehicles_overlay(tab, console):
    tab.open("/console/descriptors")
    tab.use_key("operator")
    page = tab.page
    page.wait_for_selector("#latent-plot svg")
    with console.client("operator") as client:
        windows = client.get("/v1/descriptors/embeddings", params={"limit": 1}).json()["total"]
        clusters = client.get("/v1/descriptors").json()["descriptors"]["clusters"]
        prior = client.get("/v1/priors", params={"vehicle_id": "rover-1", "limit": 1}).json()[0]
        prior_windows = client.get(f"/v1/priors/{prior['request_id']}/embeddings").json()["total"]
    assert page.locator("#latent-plot g.windows circle").count() == windows
    for c in clusters:
        drawn = page.locator(f"#latent-plot g.windows circle[data-descriptor='{c['descriptor']}']").count()
        assert drawn == c["size"]
    assert page.locator("#descriptors tbody tr").count() == len(clusters)
    assert page.locator("#latent-plot g.overlay path").count() == 0
    page.select_option("#overlay", "rover-1")
    page.wait_for_function("() => document.querySelectorAll('#latent-plot g.overlay path').length > 0")
    assert page.locator("#latent-plot g.overlay path").count() == prior_windows
    assert prior["request_id"][:12] in page.inner_text("#latent-caption")
    tab.shot("descriptors")
    # The test's priors are unconditional only when no configuration is known: these had the vehicle's.
    page.select_option("#mode", "unconditional")
    page.wait_for_function(
        "() => document.querySelector('#latent-caption').textContent.includes('unconditional')"
    )
    assert page.locator("#latent-plot g.overlay path").count() == 0
    assert "has no unconditional prior" in page.inner_text("#latent-caption")


def test_a_priors_page_shows_its_scores_weights_and_coefficients(tab, console):
    with console.client("operator") as client:
        prior = client.get("/v1/priors", params={"limit": 1}).json()[0]
    tab.open(f"/console/priors/{prior['request_id']}")
    tab.use_key("operator")
    page = tab.page
    page.wait_for_selector("#weight-bars svg")
    k = len(prior["descriptors"])
    assert page.locator("#swd-bars rect.bar").count() == page.locator("#weight-bars rect.bar").count() == k
    retained = page.locator("#weight-bars rect.bar[fill='#2458c6']").count()
    assert retained == len(prior["retained"])
    assert page.locator("#alpha tbody tr").count() == len(prior["alpha_prior"])
    gauge = page.get_attribute("#ood-gauge svg", "aria-label")
    assert gauge == f"OOD score {prior['ood_score']} against threshold {prior['ood_threshold']}"
    tab.shot("prior")
    tab.open("/console/priors")
    rows = page.locator("#priors tbody tr")
    assert rows.count() == 3
    assert re.search(r"\d", rows.nth(0).locator("td").nth(8).inner_text())  # the engine's ms
    tab.shot("priors")


def test_an_admin_activates_a_library_and_a_vehicle_key_is_refused(tab, console, browser):
    first, second = console.active_version, console.registry.list_libraries()[0].version
    assert first != second
    tab.open("/console/libraries")
    tab.use_key("vehicle")
    page = tab.page
    page.click(f"button[data-version='{second}']")
    page.wait_for_selector("#action-status.flag")
    assert "refused (403)" in page.inner_text("#action-status") and "admin" in page.inner_text(
        "#action-status"
    )
    assert console.active_version == first

    admin = Console(browser, console)
    try:
        admin.open("/console/libraries")
        admin.use_key("admin")
        admin.page.click(f"button[data-version='{second}']")
        admin.page.wait_for_selector(f"#action-status:has-text('activate: library {second[:12]} is active')")
        assert console.active_version == second
        newest = admin.page.locator("#activations tbody tr").nth(0).inner_text()
        assert "activate" in newest and second[:12] in newest and "test-admin" in newest
        admin.page.click("#rollback")
        admin.page.wait_for_selector(f"#action-status:has-text('rollback: library {first[:12]} is active')")
        assert console.active_version == first
        assert admin.page.locator("#activations tbody tr").count() == 3  # publish's, activate, rollback
        admin.shot("libraries")
        assert not admin.errors, admin.errors
    finally:
        admin.close()

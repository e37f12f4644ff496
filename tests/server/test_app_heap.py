"""The server retains the heap (vertiakd.heap) at start-up unless VERTIAKD_RETAIN_HEAP is false."""

import pytest


@pytest.mark.parametrize("setting", [True, False])
def test_the_server_retains_the_heap_when_its_setting_says_so(make_fleet, monkeypatch, setting):
    calls = []
    monkeypatch.setattr("server.app.retain_heap", lambda: calls.append(1) or True)
    make_fleet(retain_heap=setting)
    assert calls == ([1] if setting else [])

"""Repository-wide pytest set-up: fixtures of a live fleet server, shared by tests/server and
tests/client (a plugin module, so that both folders reach it without path tricks)."""

pytest_plugins = ["tests.fleet_server_fixtures"]

"""Who acts for and reads which vehicles and priors (``server.deps``), on SQLite and PostgreSQL: the
registry's bindings, their migration, ``vertiakd keys`` and the routes over HTTP."""

import pytest
from alembic import command
from sqlalchemy import inspect
from typer.testing import CliRunner

from fleet_registry import InvalidInput, NotFound, Registry, open_registry
from fleet_registry.repository import alembic_config, create_registry_engine
from fleet_registry.store import ArtifactStore
from tests.fleet_registry.old_revisions import insert_prior_before_0003, insert_vehicle_before_0004
from tests.fleet_registry.test_registry import _prior
from tests.fleet_server_fixtures import assert_error, make_test_log, post_prior
from vertiakd.cli import app

# --- the registry ------------------------------------------------------------------------------


def test_bindings_decide_which_vehicles_and_priors_a_key_sees(registry, make_bundle):
    version = registry.publish_library(make_bundle(0)).library.version
    a_id, _ = registry.create_api_key("a", ["vehicle"])
    registry.create_vehicle("va", "A's", bind_key=a_id)
    registry.create_vehicle("vb", "B's")
    b_id, _ = registry.create_api_key("b", ["vehicle"], ["vb", "vb"])
    own = registry.record_prior(_prior(version, "va", api_key_id=a_id))
    loose = registry.record_prior(_prior(version, api_key_id=a_id))  # for no vehicle
    theirs = registry.record_prior(_prior(version, "vb", api_key_id=b_id))
    assert registry.bound_vehicles(a_id) == ["va"] and registry.bound_vehicles(b_id) == ["vb"]
    assert registry.is_bound(a_id, "va") and not registry.is_bound(a_id, "vb")

    assert [v.id for v in registry.list_vehicles(visible_to=a_id)] == ["va"]
    assert [v.id for v in registry.list_vehicles()] == ["va", "vb"]
    assert registry.get_vehicle("va", visible_to=a_id).id == "va"
    with pytest.raises(NotFound, match="vehicle 'vb'"):  # as for an unknown id
        registry.get_vehicle("vb", visible_to=a_id)
    assert {p.id for p in registry.list_priors(visible_to=a_id)} == {own.id, loose.id}
    assert [p.id for p in registry.list_priors(vehicle_id="va", visible_to=a_id)] == [own.id]
    with pytest.raises(NotFound, match="vehicle 'vb'"):
        registry.list_priors(vehicle_id="vb", visible_to=a_id)
    assert registry.get_prior(loose.id, visible_to=a_id) == loose
    for hidden, key_id in [(theirs.id, a_id), (loose.id, b_id)]:
        with pytest.raises(NotFound, match="prior request"):
            registry.get_prior(hidden, visible_to=key_id)

    registry.bind_vehicle(b_id, "va")
    registry.bind_vehicle(b_id, "va")  # a no-op
    assert registry.get_prior(own.id, visible_to=b_id) == own  # a bound vehicle's whole history
    assert {p.id for p in registry.list_priors(visible_to=b_id)} == {own.id, theirs.id}
    assert registry.unbind_vehicle(b_id, "va") and not registry.unbind_vehicle(b_id, "va")
    assert registry.bound_vehicles(b_id) == ["vb"]


def test_binding_errors_name_what_is_wrong(registry):
    registry.create_vehicle("v1", "one")
    admin_id, _ = registry.create_api_key("ops", ["admin"])
    vehicle_id, _ = registry.create_api_key("rover", ["vehicle"])
    with pytest.raises(InvalidInput, match="vehicles: .*only a vehicle key is bound"):
        registry.create_api_key("reader", ["operator"], ["v1"])
    with pytest.raises(InvalidInput, match="vehicles: .*only a vehicle key is bound"):
        registry.bind_vehicle(admin_id, "v1")
    with pytest.raises(NotFound, match="vehicle 'ghost'"):
        registry.create_api_key("r2", ["vehicle"], ["v1", "ghost"])
    with pytest.raises(NotFound, match="vehicle 'ghost'"):
        registry.bind_vehicle(vehicle_id, "ghost")
    with pytest.raises(NotFound, match="api key 'nokey'"):
        registry.bind_vehicle("nokey", "v1")
    with pytest.raises(NotFound, match="api key 'nokey'"):
        registry.create_vehicle("v2", "two", bind_key="nokey")
    # Each failure left nothing: no key, no vehicle, no binding.
    assert [k.name for k in registry.list_api_keys()] == ["ops", "rover"]
    assert [v.id for v in registry.list_vehicles()] == ["v1"]
    assert registry.bound_vehicles(vehicle_id) == []


def test_bindings_survive_reopening(db_url, tmp_path):
    with open_registry(db_url, tmp_path / "artifacts") as registry:
        registry.create_vehicle("v1", "one")
        key_id, _ = registry.create_api_key("rover", ["vehicle"], ["v1"])
    with open_registry(db_url, tmp_path / "artifacts") as registry:
        assert registry.bound_vehicles(key_id) == ["v1"]


def test_the_migration_upgrades_a_registry_made_at_revision_0001(db_url, tmp_path, make_bundle):
    """Its vehicle keys keep working, with no binding inferred, and its priors stay readable."""
    engine = create_registry_engine(db_url)
    config = alembic_config()
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        command.upgrade(config, "0001")
    assert "api_key_vehicles" not in inspect(engine).get_table_names()
    # What a registry of that revision held: a vehicle key, its vehicle and a prior for it.
    old = Registry(engine, ArtifactStore(tmp_path / "artifacts"))
    version = old.publish_library(make_bundle(0)).library.version
    key_id, token = old.create_api_key("rover", ["vehicle"])
    old.close()
    insert_vehicle_before_0004(engine, "v1", "one")
    prior_id = insert_prior_before_0003(engine, _prior(version, "v1", api_key_id=key_id))

    with open_registry(db_url, tmp_path / "artifacts") as registry:
        assert registry.authenticate(token) is not None
        # No binding is inferred from the history: before 0002 a key could name any vehicle.
        assert registry.bound_vehicles(key_id) == []
        assert registry.list_vehicles(visible_to=key_id) == []
        assert registry.get_prior(prior_id, visible_to=key_id).api_key_id == key_id  # it made it
        registry.bind_vehicle(key_id, "v1")
        assert [v.id for v in registry.list_vehicles(visible_to=key_id)] == ["v1"]


# --- vertiakd keys -----------------------------------------------------------------------------


def test_keys_create_bind_list_and_unbind(db_url, tmp_path):
    where = ["--registry-url", db_url, "--artifacts", str(tmp_path / "artifacts")]
    with open_registry(db_url, tmp_path / "artifacts") as registry:
        for vehicle in ["v1", "v2"]:
            registry.create_vehicle(vehicle, vehicle)
    runner = CliRunner()

    def keys(*args):
        return runner.invoke(app, ["keys", *args, *where])

    created = keys("create", "--name", "rover", "--scope", "vehicle", "--vehicle", "v1")
    assert created.exit_code == 0, created.output
    assert "with scopes vehicle, bound to v1" in created.output.splitlines()[0]
    with open_registry(db_url, tmp_path / "artifacts") as registry:
        key = registry.authenticate(created.output.strip().splitlines()[-1])
    assert key is not None
    assert keys("bind", key.id, "v2").output.strip() == f"key {key.id} acts for vehicle v2"
    listed = keys("list")
    assert listed.exit_code == 0 and "v1,v2" in listed.output
    assert keys("unbind", key.id, "v1").output.strip() == f"key {key.id} no longer acts for vehicle v1"

    again = keys("unbind", key.id, "v1")
    assert again.exit_code == 1 and f"key {key.id} is not bound to vehicle v1" in again.output
    ghost = keys("bind", key.id, "ghost")
    assert ghost.exit_code == 1 and "vehicle 'ghost' not found" in ghost.output
    operator = keys("create", "--name", "ops", "--scope", "operator", "--vehicle", "v1")
    assert operator.exit_code == 2 and "only a vehicle key is bound" in operator.output
    with open_registry(db_url, tmp_path / "artifacts") as registry:
        assert registry.bound_vehicles(key.id) == ["v2"]
        assert [k.name for k in registry.list_api_keys()] == ["rover"]


# --- the routes ----------------------------------------------------------------------------------


def _two_vehicles(fleet):
    """Vehicle keys A (the fleet's) and B, each having registered its own vehicle and requested a
    prior for it and one for no vehicle; returns B's token and the prior ids by name."""
    _b_id, b_token = fleet.registry.create_api_key("rover-b", ["vehicle"])
    priors = {}
    for who, token in [("a", fleet.keys["vehicle"]), ("b", b_token)]:
        with fleet.client(None, headers={"X-API-Key": token}) as client:
            assert client.post("/v1/vehicles", json={"id": f"v{who}", "name": who}).status_code == 201
            for vehicle in [f"v{who}", None]:
                fields = {"vehicle_id": vehicle} if vehicle else {}
                response = post_prior(client, make_test_log(100), **fields)
                assert response.status_code == 201, response.text
                priors[f"{who}-{vehicle or 'none'}"] = response.json()["request_id"]
    return b_token, priors


def _ids(response):
    assert response.status_code == 200, response.text
    body = response.json()
    return {item.get("request_id", item.get("id")) for item in body}


@pytest.mark.slow
def test_a_vehicle_key_cannot_request_a_prior_for_another_keys_vehicle(db_url, make_fleet):
    fleet = make_fleet(registry_url=db_url)
    b_token, priors = _two_vehicles(fleet)
    with fleet.client(None, headers={"X-API-Key": b_token}) as b:
        refused = assert_error(
            post_prior(b, make_test_log(100), vehicle_id="va"), 403, "forbidden", "vehicle_id"
        )
    assert "not bound to vehicle 'va'" in refused["detail"]
    assert [p.id for p in fleet.registry.list_priors(vehicle_id="va")] == [priors["a-va"]]
    assert len(fleet.registry.list_priors()) == len(priors)  # nothing recorded


@pytest.mark.slow
def test_a_vehicle_key_reads_only_its_own_priors_and_the_vehicles_bound_to_it(db_url, make_fleet):
    fleet = make_fleet(registry_url=db_url)
    b_token, priors = _two_vehicles(fleet)
    with fleet.client(None, headers={"X-API-Key": b_token}) as b:
        assert _ids(b.get("/v1/vehicles")) == {"vb"}
        assert _ids(b.get("/v1/priors")) == {priors["b-vb"], priors["b-none"]}
        # Another's vehicle or prior answers as an unknown one does.
        for path, field in [
            ("/v1/vehicles/va", "vehicle_id"),
            (f"/v1/priors/{priors['a-va']}", "request_id"),
            (f"/v1/priors/{priors['a-none']}", "request_id"),
        ]:
            assert_error(b.get(path), 404, "not_found", field)
        assert_error(b.get("/v1/priors", params={"vehicle_id": "va"}), 404, "not_found", "vehicle_id")

        fleet.registry.bind_vehicle(fleet.registry.authenticate(b_token).id, "va")
        assert post_prior(b, make_test_log(100), vehicle_id="va").status_code == 201
        history = b.get("/v1/vehicles/va").json()["priors"]
        assert len(history) == 2 and history[1]["request_id"] == priors["a-va"]  # A's too
        assert_error(b.get(f"/v1/priors/{priors['a-none']}"), 404, "not_found", "request_id")
    with fleet.client("vehicle") as a:
        assert _ids(a.get("/v1/priors")) == {priors["a-va"], priors["a-none"], history[0]["request_id"]}


@pytest.mark.slow
def test_an_operator_reads_everything_and_writes_nothing(db_url, make_fleet):
    fleet = make_fleet(registry_url=db_url)
    _b_token, priors = _two_vehicles(fleet)
    with fleet.client("operator") as operator:
        assert _ids(operator.get("/v1/vehicles")) == {"va", "vb"}
        assert _ids(operator.get("/v1/priors")) == set(priors.values())
        assert operator.get(f"/v1/priors/{priors['b-none']}").status_code == 200
        assert len(operator.get("/v1/vehicles/va").json()["priors"]) == 1
        assert operator.get("/v1/libraries").status_code == 200
        for response in [
            post_prior(operator, make_test_log(100)),
            post_prior(operator, make_test_log(100), vehicle_id="va"),
            operator.post("/v1/vehicles", json={"id": "vc", "name": "c"}),
            operator.put("/v1/libraries/active", json={"version": fleet.active_version}),
        ]:
            assert_error(response, 403, "forbidden", "X-API-Key")
    assert len(fleet.registry.list_priors()) == len(priors) and len(fleet.registry.list_vehicles()) == 2


@pytest.mark.slow
def test_an_admin_acts_for_any_vehicle_and_its_vehicle_sees_the_prior(db_url, make_fleet):
    fleet = make_fleet(registry_url=db_url)
    _b_token, priors = _two_vehicles(fleet)
    with fleet.client("admin") as admin:
        made = post_prior(admin, make_test_log(100), vehicle_id="va")
        assert made.status_code == 201, made.text
        unknown = post_prior(admin, make_test_log(100), vehicle_id="ghost")
        assert_error(unknown, 404, "not_found", "vehicle_id")
        assert admin.post("/v1/vehicles", json={"id": "vc", "name": "c"}).status_code == 201
    record = fleet.registry.get_prior(made.json()["request_id"])
    assert (record.vehicle_id, record.api_key_id) == ("va", fleet.key_ids["admin"])
    assert fleet.registry.bound_vehicles(fleet.key_ids["admin"]) == []  # admin needs no binding
    with fleet.client("vehicle") as a:
        assert _ids(a.get("/v1/priors", params={"vehicle_id": "va"})) == {record.id, priors["a-va"]}


@pytest.mark.slow
def test_bindings_made_over_http_survive_a_restart(db_url, make_fleet):
    first = make_fleet(registry_url=db_url)
    with first.client("vehicle") as a:
        assert a.post("/v1/vehicles", json={"id": "va", "name": "a"}).status_code == 201
    token = first.keys["vehicle"]
    restarted = make_fleet(registry_url=db_url)  # a new server on the same registry
    with restarted.client(None, headers={"X-API-Key": token}) as a:
        assert post_prior(a, make_test_log(100), vehicle_id="va").status_code == 201
        assert _ids(a.get("/v1/vehicles")) == {"va"}
    with restarted.client("vehicle") as other:  # the restarted fleet's own vehicle key
        assert_error(post_prior(other, make_test_log(100), vehicle_id="va"), 403, "forbidden", "vehicle_id")


def test_a_vehicle_id_with_a_trailing_newline_is_refused(registry):
    with pytest.raises(InvalidInput, match="vehicle_id"):
        registry.create_vehicle("veh\n", "newline")
    assert registry.list_vehicles() == []

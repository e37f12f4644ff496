import io
import json
import zipfile

import numpy as np
import pytest

from tests.fleet_server_fixtures import npy_header, with_members
from vertiakd import logs
from vertiakd.config import VehicleConfig
from vertiakd.logs import (
    MAX_METADATA_BYTES,
    LogFormatError,
    LogMeta,
    RowsOf,
    declared_transitions,
    log_bytes,
    make_log,
    max_log_bytes,
    read_log,
    summarize,
    write_log,
)

S = 8


def _arrays(n: int = 30, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 8), np.float32)
    x[:, 3:5] = rng.normal(0, 0.1, (n, 2))
    x[:, 6:8] = rng.normal(0, 1, (n, 2))
    episode = np.repeat([0, 1], [n // 2, n - n // 2]).astype(np.int32)
    t = np.concatenate([np.arange(n // 2), np.arange(n - n // 2)]).astype(np.float32) * 0.1
    return {
        "x": x,
        "u": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "x_next": rng.normal(0, 0.2, (n, 6)).astype(np.float32),
        "pose": rng.normal(0, 3, (n, 6)),
        "elev_patch": rng.normal(0, 0.1, (n, S, S)).astype(np.float16),
        "rgb_patch": rng.integers(0, 256, (n, S, S, 3), dtype=np.uint8),
        "episode": episode,
        "t": t,
    }


def _meta(**kw) -> LogMeta:
    base = dict(world_id="w1-low", patch_size=S, patch_resolution=0.1, vehicle_id="v0")
    base.update(kw)
    return LogMeta(vehicle_config=VehicleConfig.parse("1,0.7,1"), **base)


def _raw_file(arrays: dict[str, np.ndarray], meta: dict | bytes | None) -> bytes:
    payload = dict(arrays)
    if meta is not None:
        raw = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
        payload["metadata"] = np.frombuffer(raw, dtype=np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **payload)
    return buf.getvalue()


def _good_meta_dict() -> dict:
    return json.loads(_meta().model_dump_json())


def test_round_trip_is_exact(tmp_path):
    log = make_log(_meta(), **_arrays())
    path = write_log(tmp_path / "a.npz", log)
    back = read_log(path)
    for name, arr in log.arrays().items():
        np.testing.assert_array_equal(getattr(back, name), arr)
        assert getattr(back, name).dtype == arr.dtype
    assert back.meta == log.meta
    assert read_log(log_bytes(log)).meta == log.meta
    assert not list(tmp_path.glob(".*.tmp"))


def test_logs_are_written_stored_and_compressed_ones_still_read():
    log = make_log(_meta(), **_arrays())
    with zipfile.ZipFile(io.BytesIO(log_bytes(log))) as zf:
        assert {info.compress_type for info in zf.infolist()} == {zipfile.ZIP_STORED}
    meta = json.loads(log.meta.model_dump_json())
    compressed = read_log(_raw_file(log.arrays(), meta))
    for name, arr in log.arrays().items():
        np.testing.assert_array_equal(getattr(compressed, name), arr)


def test_windows_stay_inside_episodes():
    log = make_log(_meta(), **_arrays(n=30))
    starts = log.window_starts(10, 3)
    assert list(starts) == [0, 3, 15, 18]
    assert list(np.flatnonzero(~log.window_rows(10, 3))) == [13, 14, 28, 29]
    assert not log.window_rows(16, 3).any()
    assert [(s.start, s.stop) for s in log.episode_slices()] == [(0, 15), (15, 30)]
    assert summarize(log)["episodes"] == 2


def _mutated(name: str, value) -> dict:
    arrays = _arrays()
    arrays[name] = value
    return arrays


nan_x = _arrays()["x"].copy()
nan_x[3, 4] = np.nan
inf_pose = _arrays()["pose"].copy()
inf_pose[0, 0] = np.inf
# Half floats (the elevation patches) take the bit test: NaN, both infinities and no false alarms on the
# largest finite value or subnormals.
bad_elev = _arrays()["elev_patch"].copy()
bad_elev[0, 0, :4] = [np.nan, np.inf, -np.inf, np.float16(65504)]
bad_elev[1, 0, 0] = np.float16(6e-8)
bad_order = _arrays()["episode"].copy()
bad_order[5] = 1

BAD_FILES = {
    "empty file": (b"", "file: .*empty"),
    "not an archive": (b"hello, this is not a zip", "file: is not a readable"),
    "truncated": (_raw_file(_arrays(), _good_meta_dict())[:-200], "file: "),
    "missing metadata": (_raw_file(_arrays(), None), "metadata: missing"),
    "metadata not JSON": (_raw_file(_arrays(), b"{not json"), "metadata: is not UTF-8 JSON"),
    "version mismatch": (
        _raw_file(_arrays(), {**_good_meta_dict(), "format_version": 99}),
        "format_version: version 99 is not supported",
    ),
    "missing field": (
        _raw_file({k: v for k, v in _arrays().items() if k != "u"}, _good_meta_dict()),
        "u: missing field",
    ),
    "wrong shape": (
        _raw_file(_mutated("x_next", np.zeros((30, 5), np.float32)), _good_meta_dict()),
        "x_next: wrong shape",
    ),
    "patch size mismatch": (
        _raw_file(_mutated("elev_patch", np.zeros((30, 4, 4), np.float16)), _good_meta_dict()),
        "elev_patch: wrong shape",
    ),
    "NaN": (_raw_file(_mutated("x", nan_x), _good_meta_dict()), "x: contains 1 NaN or Inf"),
    "Inf": (_raw_file(_mutated("pose", inf_pose), _good_meta_dict()), "pose: contains 1 NaN or Inf"),
    "NaN and Inf elevation": (
        _raw_file(_mutated("elev_patch", bad_elev), _good_meta_dict()),
        "elev_patch: contains 3 NaN or Inf",
    ),
    "wrong dtype": (
        _raw_file(_mutated("rgb_patch", np.zeros((30, S, S, 3), np.float32)), _good_meta_dict()),
        "rgb_patch: wrong dtype",
    ),
    "row count mismatch": (
        _raw_file(_mutated("t", np.arange(29, dtype=np.float32)), _good_meta_dict()),
        "t: has 29 rows",
    ),
    "no transitions": (
        _raw_file({k: v[:0] for k, v in _arrays().items()}, _good_meta_dict()),
        "x: the log contains no transitions",
    ),
    "controls out of range": (
        _raw_file(_mutated("u", np.full((30, 2), 3, np.float32)), _good_meta_dict()),
        "u: controls",
    ),
    "episodes interleaved": (
        _raw_file(_mutated("episode", bad_order), _good_meta_dict()),
        "episode: rows of each",
    ),
    "bad vehicle config": (
        _raw_file(_arrays(), {**_good_meta_dict(), "vehicle_config": {"mass_scale": 1.0}}),
        "metadata.vehicle_config.tire_friction",
    ),
    "object array (pickle)": (
        _raw_file(_mutated("t", np.array([object()] * 30, dtype=object)), _good_meta_dict()),
        "file: holds data that cannot be read without pickle",
    ),
}


@pytest.mark.parametrize("kind", sorted(BAD_FILES))
def test_reader_refuses_bad_files_naming_the_problem(kind, tmp_path):
    data, pattern = BAD_FILES[kind]
    with pytest.raises(LogFormatError, match=pattern):
        read_log(data)
    path = tmp_path / "bad.npz"
    path.write_bytes(data)
    with pytest.raises(LogFormatError, match=pattern):
        read_log(path)
    with pytest.raises(LogFormatError, match=pattern):  # a file object, as the server passes its upload
        read_log(io.BytesIO(data))
    with pytest.raises(LogFormatError, match=pattern):  # memory-mapped: the same checks
        read_log(path, mmap=True)


def test_corrupted_member_is_refused():
    data = bytearray(log_bytes(make_log(_meta(), **_arrays())))
    for offset in (len(data) // 3, len(data) // 2):
        data[offset] ^= 0xFF
    with pytest.raises(LogFormatError, match="file: "):
        read_log(bytes(data))


def test_a_mapped_log_reads_the_same_arrays_from_the_file(tmp_path):
    log = make_log(_meta(), **_arrays(n=40))
    path = write_log(tmp_path / "a.npz", log)
    mapped = read_log(path, mmap=True)
    for name, arr in log.arrays().items():
        got = getattr(mapped, name)
        assert isinstance(got, np.memmap) and not got.flags.writeable, name
        np.testing.assert_array_equal(got, arr)
        assert got.dtype == arr.dtype
    assert mapped.meta == log.meta
    # A deflated log has nothing to map: its arrays are read, the same values.
    deflated = tmp_path / "deflated.npz"
    deflated.write_bytes(_raw_file(log.arrays(), json.loads(log.meta.model_dump_json())))
    back = read_log(deflated, mmap=True)
    assert not isinstance(back.elev_patch, np.memmap)
    np.testing.assert_array_equal(back.elev_patch, log.elev_patch)


def test_a_mapped_log_with_a_corrupted_patch_is_refused(tmp_path):
    log = make_log(_meta(), **_arrays(n=40))
    data = bytearray(log_bytes(log))
    with zipfile.ZipFile(io.BytesIO(bytes(data))) as zf:
        info = zf.getinfo("elev_patch.npy")
    data[info.header_offset + 200] ^= 0xFF  # inside the member's data, past its local and npy headers
    path = tmp_path / "bad.npz"
    path.write_bytes(bytes(data))
    with pytest.raises(LogFormatError, match="Bad CRC-32 for file 'elev_patch.npy'"):
        read_log(path, mmap=True)


def test_rows_of_several_arrays_gather_as_their_concatenation():
    rng = np.random.default_rng(0)
    parts = [rng.normal(size=(n, 3, 2)).astype(np.float32) for n in (5, 1, 7)]
    whole, rows = np.concatenate(parts), RowsOf(parts)
    assert rows.shape == whole.shape and len(rows) == 13 and rows.dtype == np.float32
    index = np.array([12, 0, 5, 6, 5, 4, -1])
    np.testing.assert_array_equal(rows[index], whole[index])
    np.testing.assert_array_equal(rows[2:9], whole[2:9])
    with pytest.raises(IndexError, match="out of range for 13 rows"):
        rows[np.array([13])]
    with pytest.raises(ValueError, match="disagree"):
        RowsOf([parts[0], parts[0][:, :2]])


def test_archive_that_expands_too_far_is_refused():
    data = log_bytes(make_log(_meta(), **_arrays()))
    with pytest.raises(LogFormatError, match="over the limit"):
        read_log(data, max_uncompressed_bytes=1000)


def test_a_header_claiming_a_huge_array_is_refused_before_anything_is_allocated():
    data = with_members(log_bytes(make_log(_meta(), **_arrays(n=4))), x=npy_header("<f4", (2**40, 8)))
    assert len(data) < 6000
    with pytest.raises(LogFormatError, match=r"x: declares shape \(1099511627776, 8\) of float32") as info:
        read_log(data)
    assert info.value.field == "x"
    with pytest.raises(LogFormatError, match=r"x: declares shape \(1099511627776, 8\)"):
        declared_transitions(io.BytesIO(data))


def test_a_log_is_refused_by_its_declared_size_before_its_arrays_are_read(monkeypatch):
    log = make_log(_meta(), **_arrays(n=30))
    arrays = sum(a.nbytes for a in log.arrays().values())
    assert max_log_bytes(30, S) == arrays + MAX_METADATA_BYTES
    size = arrays + len(log.meta.model_dump_json().encode())
    read = []
    real = logs._read_array
    monkeypatch.setattr(logs, "_read_array", lambda zf, name: read.append(name) or real(zf, name))
    assert declared_transitions(io.BytesIO(log_bytes(log))) == 30
    with pytest.raises(LogFormatError, match=f"file: expands to {size} bytes, over the limit"):
        read_log(log_bytes(log), max_uncompressed_bytes=size - 1)
    assert read == ["metadata", "metadata"]
    assert len(read_log(log_bytes(log), max_uncompressed_bytes=size)) == 30


@pytest.mark.parametrize(
    ("member", "pattern"),
    [
        ("t", r"t: declares shape \(30,\) of float32 \(120 bytes\) but holds 124 bytes"),
        ("metadata", "metadata: declares shape"),
    ],
    ids=["array", "metadata"],
)
def test_a_member_with_more_data_than_its_header_declares_is_refused(member, pattern):
    log = make_log(_meta(), **_arrays(n=30))
    with zipfile.ZipFile(io.BytesIO(log_bytes(log))) as zf:
        padded = zf.read(f"{member}.npy") + b"\0" * 4
    with pytest.raises(LogFormatError, match=pattern):
        read_log(with_members(log_bytes(log), **{member: padded}))


def test_an_archive_listing_too_many_members_is_refused_before_zipfile_reads_the_list():
    log = make_log(_meta(), **_arrays())
    padding = {f"pad{i}": b"" for i in range(2000)}  # each ~50 bytes of the central directory
    data = with_members(log_bytes(log), **padding)
    with pytest.raises(LogFormatError, match=r"file: lists \d+ bytes of members, over the limit of 65536"):
        read_log(data)
    assert (
        len(read_log(with_members(log_bytes(log), **dict(list(padding.items())[:100])))) == 30
    )  # extra members are ignored


def test_metadata_nested_too_deeply_or_too_large_is_refused():
    log = make_log(_meta(), **_arrays())
    deep = b'{"extra": {"a": ' + b"[" * 100_000 + b"]" * 100_000 + b"}}"
    with pytest.raises(LogFormatError, match="metadata: nests its JSON too deeply"):
        read_log(_raw_file(log.arrays(), deep))
    huge = json.dumps({**_good_meta_dict(), "extra": {"pad": "x" * MAX_METADATA_BYTES}}).encode()
    with pytest.raises(LogFormatError, match=f"metadata: is {len(huge)} bytes, over the limit"):
        read_log(_raw_file(log.arrays(), huge))


def test_missing_path_is_named(tmp_path):
    with pytest.raises(LogFormatError, match="does not exist"):
        read_log(tmp_path / "nope.npz")


def test_with_vehicle_config_replaces_only_the_configuration():
    log = make_log(_meta(), **_arrays())
    config = VehicleConfig(mass_scale=1.5, tire_friction=0.7, spring_scale=0.9)
    tagged = log.with_vehicle_config(config)
    assert tagged.meta.vehicle_config == config
    assert tagged.meta.model_copy(update={"vehicle_config": log.meta.vehicle_config}) == log.meta
    assert log.meta.vehicle_config != config  # the original is left as it was
    originals, shared = log.arrays(), tagged.arrays()
    assert all(np.shares_memory(originals[name], shared[name]) for name in originals)
    assert tagged.with_vehicle_config(None).meta.vehicle_config is None

import pytest

from tests.tiny import cached_tiny


@pytest.fixture(scope="session")
def tiny_library(tmp_path_factory, pytestconfig):
    """(dataset dir, bundle dir) of a real tiny library, built once per session or copied from pytest's
    cache (``.pytest_cache``) when the code that builds it is unchanged (:func:`tests.tiny.cached_tiny`)."""
    cache = pytestconfig.cache.mkdir("vertiakd-tiny-library") if pytestconfig.cache is not None else None
    return cached_tiny(cache, tmp_path_factory.mktemp("tiny"))

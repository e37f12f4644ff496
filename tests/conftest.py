import pytest

from tests.tiny import build_tiny


@pytest.fixture(scope="session")
def tiny_library(tmp_path_factory):
    """(dataset dir, bundle dir) of a real tiny library, trained once per session."""
    return build_tiny(tmp_path_factory.mktemp("tiny"))

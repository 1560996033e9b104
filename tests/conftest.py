import pytest

import angtri  # noqa: F401  (loads the system zlib before pycolmap)
from tests.helpers import REALDATA


@pytest.fixture(scope="session")
def realdata():
    if not REALDATA.is_dir():
        pytest.skip(f"real data not found at {REALDATA} (set ANGTRI_REALDATA)")
    return REALDATA

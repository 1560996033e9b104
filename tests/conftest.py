import os
from pathlib import Path

import pytest

import angtri  # noqa: F401  (loads the system zlib before pycolmap)

ROOT = Path(__file__).resolve().parents[1]
REALDATA = Path(os.environ.get("ANGTRI_REALDATA", ROOT.parent / "shared" / "realdata"))
FIXTURES = ROOT / "data_fixtures"


@pytest.fixture(scope="session")
def realdata():
    if not REALDATA.is_dir():
        pytest.skip(f"real data not found at {REALDATA} (set ANGTRI_REALDATA)")
    return REALDATA

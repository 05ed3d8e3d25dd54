import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
torch.set_num_threads(2)

from demo_fixture import make_dataset  # noqa: E402


@pytest.fixture(scope="session")
def demo_root(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("demos") / "ds")

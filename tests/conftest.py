import os

import pytest
import torch

# Two pytest workers on two cores: one thread each avoids oversubscription.
torch.set_num_threads(1)
os.environ.setdefault("WANDB_MODE", "offline")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)

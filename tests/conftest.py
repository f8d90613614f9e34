"""Suite-wide test settings."""
from __future__ import annotations

import torch

# Tests check behaviour, not speed; on a small shared machine torch's default thread pool makes the many
# small operations of these tests several times slower than one thread (measured: 5-10x under load).
torch.set_num_threads(1)

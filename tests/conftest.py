import os
import sys
from pathlib import Path

# Nothing in the tests may wait for a W&B login or reach a model hub.
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

# Synthetic shards and the `vae: synthetic` VAE are cached across test sessions here (a fresh
# clone trains the VAE once), never in the user's own cache.
os.environ.setdefault("DRIVELAW_CACHE", str(Path(__file__).parents[1] / ".pytest_cache" / "drivelaw"))

sys.path.insert(0, str(Path(__file__).parent))

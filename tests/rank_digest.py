"""A test callback (test_distributed.py): at the end of a fit, each rank writes a digest of its
trained modules' parameters (one float64 sum per tensor) to ``<path>.<rank>.json``, so a test can
tell whether data-parallel ranks kept the same weights."""

import json

import lightning as L


class ParameterDigest(L.Callback):
    def __init__(self, path: str, modules: tuple[str, ...] = ("vae", "discriminator")) -> None:
        self.path, self.modules = path, modules

    def on_fit_end(self, trainer, pl_module) -> None:
        digest = {name: [float(p.detach().double().sum()) for p in getattr(pl_module, name).parameters()] for name in self.modules}
        with open(f"{self.path}.{trainer.global_rank}.json", "w") as handle:
            json.dump(digest, handle)

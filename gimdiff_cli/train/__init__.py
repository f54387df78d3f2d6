"""Training (`gimdiff train CONFIG`): config, data, stages, loop, checkpoints (docs/training.md).

| module           | owns |
|------------------|------|
| `config.py`      | the YAML config as frozen dataclasses; unknown keys named; `--set` overrides (no torch) |
| `data.py`        | reading a `convert` folder, chart-aware resampling, rotation, the stateless sample order |
| `stages.py`      | per stage: what trains, the objective (loss), its inputs, the geometry latent scale |
| `loop.py`        | `train(cfg, run_dir)`: DDP, optimiser, schedule, EMA, metrics, checkpoints, the bundle |
| `checkpoint.py`  | atomic checkpoint folders: safetensors weights + a weights_only-loadable state |
| `sample_data.py` | a tiny dataset through the real converter; `tiny_base.py`: a tiny SD folder |

Names load on first use (PEP 562): `import gimdiff_cli.train.config` needs neither torch nor diffusers.
"""

from gimdiff_cli.lazy import lazy_exports

_EXPORTS = {
    "TrainConfig": "gimdiff_cli.train.config",
    "StageConfig": "gimdiff_cli.train.config",
    "load_config": "gimdiff_cli.train.config",
    "apply_override": "gimdiff_cli.train.config",
    "train": "gimdiff_cli.train.loop",
    "make_sample_data": "gimdiff_cli.train.sample_data",
    "write_tiny_sd": "gimdiff_cli.train.tiny_base",
}

__all__ = sorted(_EXPORTS)

__getattr__ = lazy_exports(__name__, _EXPORTS)

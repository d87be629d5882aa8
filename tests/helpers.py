"""What several test modules share: composing the example stages' hydra configs as their ``@hydra.main`` does."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "examples" / "config"


def compose(name, overrides):
    """The config ``examples/config/<name>.yaml`` with hydra ``overrides`` applied (a DictConfig)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return hydra_compose(config_name=name, overrides=overrides)

"""Training: ground-truth overlap maps, losses, sampling, the three-stage loop, checkpoints."""

from c2f_jax.training.checkpointing import load_pretrained

__all__ = ["load_pretrained", "train_and_evaluate"]


def __getattr__(name):
    if name == "train_and_evaluate":
        from c2f_jax.training.loop import train_and_evaluate

        return train_and_evaluate
    raise AttributeError(name)

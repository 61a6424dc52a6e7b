"""DAP-Pose trainer: data, model, losses, training, evaluation and export."""

__version__ = "0.1.0"

"""The third-party lines a run has no use for, silenced one by one by their words (and, for a
warning, its category), never by a blanket filter: a warning about the user's own setting (AMP on
a CPU, a GPU asked for and absent) still shows, and so does anything new.

Installed by the entry points (`python -m bench`, `bench.evaluate`) in every process that runs a
job, sweep workers included; importing the harness as a library silences nothing.
"""

from __future__ import annotations

import logging
import warnings

# (the start of the message, as a regular expression; its category; why it is noise here)
WARNINGS = [
    (r"The `srun` command is available on your system but is not used", UserWarning),  # Lightning, wherever SLURM is installed; hydra/launcher=slurm runs jobs under srun itself
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning),  # torch 2.13 about Lightning 2.6's own pytree code
]
# Lightning's rank-zero info lines; its logger is named after whichever of lightning /
# pytorch_lightning was imported last, so each name gets the filter.
RANK_ZERO_LINES = (
    "GPU available:", "TPU available:",  # the accelerator is the config's trainer.accelerator, logged with the run
    "💡 Tip:",  # advertisements for litlogger and litmodels
    "`Trainer.fit` stopped:",  # the harness says how training ended: "training ended at step N (plateau)"
    "Restoring states from the checkpoint path", "Loaded model weights from the checkpoint",  # test() reading best.ckpt, named by the harness
)
# {logger: the starts of its messages to drop}
LOG_LINES = {
    **dict.fromkeys(("lightning.pytorch.utilities.rank_zero", "pytorch_lightning.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"), RANK_ZERO_LINES),
    "mlflow.store.db.utils": ("Creating initial MLflow database tables", "Updating database tables"),
    "mlflow.pytorch": ("Saving pytorch model by Pickle or CloudPickle",),  # the harness pickles on purpose (docs/evaluation.md: the logged model)
}


class DropLines(logging.Filter):
    def __init__(self, starts: tuple[str, ...]):
        super().__init__()
        self.starts = starts

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(self.starts)


def install() -> None:
    for message, category in WARNINGS:
        warnings.filterwarnings("ignore", message=message, category=category)
    for name, starts in LOG_LINES.items():
        logger = logging.getLogger(name)
        if not any(isinstance(f, DropLines) for f in logger.filters):
            logger.addFilter(DropLines(starts))

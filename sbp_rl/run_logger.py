"""What a recipe run logs to: TorchRL's CSV logger always, and the backend the config asks for.

The CSV files are the run's plain-text record (``recipes/evaluate`` draws its curves from them),
so they are written whatever ``logger.backend`` says; W&B or TensorBoard log the same
metrics beside them. TorchRL has one logger per backend and no fan-out, hence this small class.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["RunLogger"]


class RunLogger:
    """TorchRL's :class:`~torchrl.record.loggers.CSVLogger` plus an optional second backend.

    Every metric goes to both. Videos and images are files in the run dir (mp4 / png, written by
    their makers); the CSV logger records where they are (``videos.txt`` / ``images.txt`` beside
    its scalars), and W&B shows them (``wandb.Video`` / ``wandb.Image`` of the file).

    Args:
        csv (CSVLogger): the CSV logger.
        backend (Logger, optional): the other TorchRL logger. Defaults to ``None``.

    Examples:
        >>> import tempfile
        >>> from torchrl.record.loggers import CSVLogger
        >>> folder = tempfile.mkdtemp()
        >>> logger = RunLogger(CSVLogger("run", log_dir=folder))
        >>> logger.log_metrics({"train/loss": 0.5}, step=10)
        >>> (Path(folder) / "run" / "scalars" / "train" / "loss.csv").read_text()
        '10,0.5\\n'
    """

    def __init__(self, csv: Any, backend: Any | None = None) -> None:
        self.csv = csv
        self.backend = backend
        self._log_dir = Path(csv.experiment.log_dir).resolve()

    @property
    def loggers(self) -> list[Any]:
        """The TorchRL loggers written to: the CSV logger first."""
        return [self.csv] + ([self.backend] if self.backend is not None else [])

    @property
    def log_dir(self) -> Path:
        """The CSV logger's folder of this run, absolute (``scalars/`` and the media lists)."""
        return self._log_dir

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        """Log one scalar to every logger."""
        for logger in self.loggers:
            logger.log_scalar(name, value, step=step)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Log scalars to every logger."""
        for logger in self.loggers:
            logger.log_metrics(dict(metrics), step=step)

    def log_hparams(self, config: Mapping[str, Any]) -> None:
        """Log the run's resolved config (once per run): to CSV as dotted keys (``texts/hparams0.txt``),
        to W&B as it is, to the other backends as dotted keys with scalar values."""
        flat = {
            k: v if isinstance(v, (bool, int, float, str)) else str(v)
            for k, v in _flatten(config).items()
        }
        self.csv.log_hparams(flat)
        if self.backend is not None:
            self.backend.log_hparams(dict(config) if _is_wandb(self.backend) else flat)

    def log_video(self, name: str, path: str | Path, step: int | None = None) -> None:
        """Record an mp4 file of the run dir under ``name`` (W&B uploads it)."""
        self._log_media("videos", name, Path(path), step)

    def log_image(self, name: str, path: str | Path, step: int | None = None) -> None:
        """Record a png file of the run dir under ``name`` (W&B uploads it)."""
        self._log_media("images", name, Path(path), step)

    def _log_media(self, kind: str, name: str, path: Path, step: int | None) -> None:
        with open(self.log_dir / f"{kind}.txt", "a") as f:
            f.write(f"{step},{name},{path.resolve()}\n")
        if _is_wandb(self.backend):
            import wandb

            media = (
                wandb.Video(str(path), format="mp4") if kind == "videos" else wandb.Image(str(path))
            )
            # log_scalar hands the value to wandb as it is, with the logger's own step handling
            self.backend.log_scalar(name, media, step=step)

    def state_dict(self) -> dict[str, Any]:
        """Both loggers' states (names and counters), for a checkpoint."""
        return {
            "csv": self.csv.state_dict(),
            "backend": self.backend.state_dict() if self.backend is not None else None,
        }

    def finish(self) -> None:
        """End the backend's run (W&B's ``finish``), so that its files are complete."""
        finish = getattr(getattr(self.backend, "experiment", None), "finish", None)
        if callable(finish):
            finish()


def _is_wandb(logger: Any) -> bool:
    return type(logger).__name__ == "WandbLogger"


def _flatten(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat

"""`--wandb`: a run's TensorBoard scalars and its summary, mirrored to Weights & Biases.

One W&B run per run directory: named after the directory, the run's config.json as its
config, its files in RUN_DIR/wandb and its id in RUN_DIR/wandb/run-id, so that `--resume`
continues the same W&B run (the seeds of a `--seeds` run: one each, grouped by their parent
folder's name). WANDB_MODE=offline needs no account or network; `wandb sync
RUN_DIR/wandb/offline-run-*` uploads such a run later. The run directory's own files stay the
record: a W&B failure is said in one line and the run goes on without W&B. wandb is imported
only here, only with the flag on.
"""

from __future__ import annotations

import secrets
import sys
from pathlib import Path

MISSING = "wandb is not installed: pip install 'mqncqr[wandb]'"
ID_FILE = "run-id"  # in RUN_DIR/wandb: the W&B run's id, for --resume


def require() -> None:
    """ValueError(MISSING) where wandb cannot be imported (before any run directory is made)."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ValueError(MISSING) from None


class WandbSink:
    """The W&B run of one run directory: `log` gets the scalars TensorBoard gets, `finish` the
    summary (or None: the training stopped early, the W&B run ends as failed)."""

    def __init__(self, out: str | Path, config: dict, project: str):
        self.run, self.start = None, 0
        out = Path(out)
        try:
            import wandb

            folder = out / "wandb"
            folder.mkdir(parents=True, exist_ok=True)
            id_file = folder / ID_FILE
            run_id = id_file.read_text().strip() if id_file.is_file() else ""
            if not run_id:  # kept before the W&B run starts: a crash after it still resumes
                run_id = secrets.token_hex(6)  # W&B's own ids: [a-z0-9]
                id_file.write_text(run_id + "\n")
            self.run = wandb.init(
                project=project, name=out.name, id=run_id, resume="allow", dir=str(out),
                config=config, reinit="create_new",  # the seeds' runs side by side
                group=out.parent.name if config.get("vmapped_with_seeds") else None,
                settings=wandb.Settings(console="off"))  # not the progress bar's stream
            # a resumed online run's history is at this step: the steps logged before the
            # run stopped are recomputed identically, and W&B would refuse them one by one
            self.start = self.run.step
        except Exception as err:  # noqa: BLE001 - whatever W&B raises, the run goes on
            self._failed(err)

    def log(self, values: dict, step: int) -> None:
        if self.run is not None and step >= self.start:
            try:
                self.run.log(values, step=step)
            except Exception as err:  # noqa: BLE001
                self._failed(err)

    def finish(self, summary: dict | None = None) -> None:
        if self.run is None:
            return
        try:
            if summary is not None:
                self.run.summary.update(summary)
            self.run.finish(exit_code=0 if summary is not None else 1)
        except Exception as err:  # noqa: BLE001
            self._failed(err)
        self.run = None

    def _failed(self, err: Exception) -> None:
        text = " ".join(str(err).split()) or "no message"
        print(f"mqncqr: warning: W&B failed ({type(err).__name__}: {text}); the run goes on "
              "without it, its own logs are kept", file=sys.stderr, flush=True)
        run, self.run = self.run, None
        if run is not None:
            try:
                run.finish(exit_code=1)
            except Exception:  # noqa: BLE001, S110 - already said W&B failed
                pass

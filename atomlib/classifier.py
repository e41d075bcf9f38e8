"""Did the adatom move? The paper's current-trace CNN (Methods), its training and its checkpoints.

* :class:`MovementClassifier` — the 1-D CNN (:class:`MovementCNN`): the trace is standardised and
  repeated/truncated to 2048 samples; two convolutions (kernel 64, stride 2), each followed by max-pooling
  (kernel 4, stride 2) and dropout 0.1; a fully connected layer with a sigmoid; Adam, learning rate 10⁻³,
  minibatch 64. Pretrained (:func:`pretrain_classifier`) on ~10 000 labelled traces of an earlier experiment
  (:mod:`atomlib.classifier_data`: simulated, or the published ones), then trained on with new traces during RL
  (:meth:`MovementClassifier.update`).

The empirical formula (:class:`~atomlib.traces.EmpiricalFormula`) and the trace checks live in
:mod:`atomlib.traces`; the scan rule that uses both detectors in :mod:`atomlib.scan_policy`.

Departures from the paper, each on purpose:

* Traces longer than 2048 samples (tip paths over ~2 nm) are cut into overlapping 2048-sample windows that
  cover the whole trace and the prediction is the largest window probability ("windows", the default);
  plain truncation (``long_traces="truncate"``, the paper) loses the hops at the end of the path. Training
  uses the same max over windows (a multiple-instance loss), so training and inference agree.
* The network outputs a logit; the sigmoid is applied in :meth:`MovementClassifier.predict_proba` and inside
  the loss (``BCEWithLogitsLoss``), which is the same model and numerically safer.
* The paper's published code used stride 4 and one channel; the channel count here is a parameter
  (:class:`ClassifierConfig`), and inference always runs in eval mode (dropout off).

Bad input raises :class:`~atomlib.traces.TraceError` (see :func:`~atomlib.traces.validate_trace`).
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.special import expit
from torch import nn

from atomlib.classifier_data import TraceDataset, check_labels, simulate_labelled_traces
from atomlib.data.safeload import read_regular_file
from atomlib.data.store import atomic_write
from atomlib.torch_state import state_to_arrays, state_to_tensors
from atomlib.traces import (
    INPUT_SAMPLES,
    TraceError,
    as_trace_list,
    standardise_trace,
    trace_windows,
)

__all__ = [
    "ClassifierConfig",
    "MovementCNN",
    "MovementClassifier",
    "classification_metrics",
    "load_or_pretrain",
    "pretrain_classifier",
]

_FORMAT = "atomlib.classifier"
CLASSIFIER_MAX_BYTES = 2**30
"""Largest classifier file read (weights, optimiser and replay memory of the paper's CNN are a few MB)."""
_FORMAT_VERSION = 1


# -- the CNN --------------------------------------------------------------------------------------------------
def _feature_samples(c: ClassifierConfig) -> int:
    n = c.input_samples
    for _ in range(2):
        n = (n - c.kernel) // c.stride + 1
        n = (n - c.pool_kernel) // c.pool_stride + 1
    return n


@dataclass(frozen=True)
class ClassifierConfig:
    """Architecture and training of the current-trace CNN (defaults: the paper's Methods)."""

    input_samples: int = INPUT_SAMPLES
    """Length every trace is repeated/truncated to, samples."""
    channels: int = 8
    """Feature maps of each convolution (the paper's published code used 1)."""
    kernel: int = 64
    """Convolution kernel size, samples."""
    stride: int = 2
    """Convolution stride, samples."""
    pool_kernel: int = 4
    """Max-pooling kernel, samples."""
    pool_stride: int = 2
    """Max-pooling stride, samples."""
    dropout: float = 0.1
    """Dropout probability after each pooling layer (training only)."""
    learning_rate: float = 1e-3
    """Adam learning rate of pretraining (the paper's)."""
    update_learning_rate: float = 1e-4
    """Adam learning rate of continued training, a tenth of pretraining's so that fine-tuning on an RL run's
    skewed labelled traces keeps the held-out TPR (``benchmarks/measure_scan_policy_training.py`` reports it)."""
    batch_size: int = 64
    """Minibatch size, traces."""
    epochs: int = 8
    """Passes over the pretraining set."""
    update_epochs: int = 2
    """Passes over the new traces (plus as many remembered ones) in one :meth:`MovementClassifier.update`."""
    memory_size: int = 1024
    """Traces kept (a reservoir sample of everything trained on, saved with the weights) to mix into continued
    training, so that it does not forget the pretraining."""
    replay_ratio: int = 3
    """Remembered traces mixed into an :meth:`MovementClassifier.update` per new trace."""
    threshold: float = 0.5
    """P(moved) at or above which :meth:`MovementClassifier.predict` says moved."""
    long_traces: str = "windows"
    """Traces longer than ``input_samples``: ``windows`` (max over covering windows) or ``truncate`` (paper)."""

    def __post_init__(self) -> None:
        for name in ("input_samples", "channels", "kernel", "stride", "pool_kernel", "pool_stride", "batch_size",
                     "epochs", "update_epochs", "memory_size", "replay_ratio"):
            v = getattr(self, name)
            zero_ok = name in ("epochs", "update_epochs", "memory_size", "replay_ratio")
            if not (isinstance(v, (int, np.integer)) and v >= (0 if zero_ok else 1)):
                raise ValueError(f"ClassifierConfig.{name} must be a positive integer, got {v!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ClassifierConfig.dropout must be in [0, 1), got {self.dropout!r}")
        for name in ("learning_rate", "update_learning_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ClassifierConfig.{name} must be > 0, got {v!r}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"ClassifierConfig.threshold must be in (0, 1), got {self.threshold!r}")
        if self.long_traces not in ("windows", "truncate"):
            raise ValueError(f"ClassifierConfig.long_traces must be 'windows' or 'truncate', got {self.long_traces!r}")
        if _feature_samples(self) < 1:
            raise ValueError(f"ClassifierConfig: input_samples={self.input_samples} is too short for the layers")


class MovementCNN(nn.Module):
    """conv(k 64, s 2) → ReLU → maxpool(4, 2) → dropout → conv → ReLU → maxpool → dropout → linear → logit.

    Input (batch, samples) or (batch, 1, samples) of standardised current; output (batch,) logits of P(moved).
    The paper does not name the activation; ReLU is the common choice.
    """

    def __init__(self, config: ClassifierConfig | None = None) -> None:
        super().__init__()
        c = config if config is not None else ClassifierConfig()
        self.features = nn.Sequential(
            nn.Conv1d(1, c.channels, c.kernel, stride=c.stride),
            nn.ReLU(),
            nn.MaxPool1d(c.pool_kernel, stride=c.pool_stride),
            nn.Dropout(c.dropout),
            nn.Conv1d(c.channels, c.channels, c.kernel, stride=c.stride),
            nn.ReLU(),
            nn.MaxPool1d(c.pool_kernel, stride=c.pool_stride),
            nn.Dropout(c.dropout),
        )
        self.head = nn.Linear(c.channels * self.feature_samples(c), 1)

    @staticmethod
    def feature_samples(c: ClassifierConfig) -> int:
        """Length of each feature map after the two conv + pool stages, samples (107 for the paper's)."""
        return _feature_samples(c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(1)
        return self.head(self.features(x).flatten(1)).squeeze(1)


def classification_metrics(predicted: Any, labels: Any) -> dict[str, Any]:
    """Accuracy, true-positive rate (moved, caught) and true-negative rate (stayed, let pass).

    Rates of a class that is absent are None.
    """
    p = np.asarray(predicted, dtype=bool).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    if p.shape != y.shape:
        raise ValueError(f"predicted has {p.size} entries, labels {y.size}")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    return {
        "n": int(y.size), "n_moved": n_pos, "n_stayed": n_neg,
        "accuracy": float(np.mean(p == y)) if y.size else None,
        "tpr": float(np.mean(p[y])) if n_pos else None,
        "tnr": float(np.mean(~p[~y])) if n_neg else None,
    }


def _torch_seed(rng: np.random.Generator) -> int:
    return int(rng.integers(2**62))


class MovementClassifier:
    """The paper's current-trace CNN with its preprocessing, training, continued training and checkpoints.

    Parameters
    ----------
    config : architecture and training hyper-parameters (the paper's by default; ``channels`` is free).
    seed : seed of the classifier's own random streams (weights, shuffling, dropout, memory); the global
        torch and numpy generators are neither used nor disturbed. Same seed and data → same weights.

    Examples
    --------
    >>> clf, report = pretrain_classifier(n_traces=10_000, seed=0)      # doctest: +SKIP
    >>> clf.predict_proba(manipulation.current_A)                        # doctest: +SKIP
    0.998
    """

    def __init__(self, config: ClassifierConfig | None = None, *, seed: int | None = 0) -> None:
        self.config = config if config is not None else ClassifierConfig()
        self._rng = np.random.default_rng(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(_torch_seed(self._rng))
            self.model = MovementCNN(self.config)
        self.model.eval()
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.learning_rate)
        self.n_trained = 0
        """Traces seen in training so far (with repeats over epochs)."""
        self.n_updates = 0
        """Calls of :meth:`update` so far."""
        self._mem_x: list[np.ndarray] = []  # remembered traces (windows), for continued training
        self._mem_y: list[bool] = []
        self._mem_seen = 0

    # -- preprocessing ------------------------------------------------------------------------------------
    def prepare(self, traces: Any) -> tuple[list[np.ndarray], bool]:
        """Standardise and window each trace: a list of (n_windows, input_samples) float32 arrays."""
        items, single = as_trace_list(traces)
        out = []
        for i, t in enumerate(items):
            try:
                z = standardise_trace(t)
            except TraceError as exc:
                raise TraceError(f"trace {i}: {exc}" if not single else str(exc)) from None
            out.append(trace_windows(z, self.config.input_samples, self.config.long_traces))
        return out, single

    # -- inference ----------------------------------------------------------------------------------------
    def _logits(self, windows: list[np.ndarray], chunk: int = 512) -> np.ndarray:
        """Per-trace logit: the largest window logit."""
        flat = np.concatenate(windows)
        owner = np.repeat(np.arange(len(windows)), [len(w) for w in windows])
        self.model.eval()  # dropout off, whatever state training left it in
        with torch.inference_mode():
            out = np.concatenate([
                self.model(torch.from_numpy(flat[i:i + chunk])).numpy() for i in range(0, len(flat), chunk)
            ])
        best = np.full(len(windows), -np.inf)
        np.maximum.at(best, owner, out)
        return best

    def predict_proba(self, traces: Any) -> float | np.ndarray:
        """P(the adatom moved) for one trace (a float) or a batch (an array).

        Parameters
        ----------
        traces : one 1-D current trace (A), or a sequence of them (any lengths ≥ 32), or a 2-D array of rows.

        Raises
        ------
        TraceError
            On any trace that :func:`validate_trace` refuses (the message names it).
        """
        windows, single = self.prepare(traces)
        p = expit(self._logits(windows))  # no overflow warning for very confident logits
        return float(p[0]) if single else p

    def predict(self, traces: Any) -> bool | np.ndarray:
        """Whether the adatom moved: P(moved) ≥ ``config.threshold``."""
        p = self.predict_proba(traces)
        return bool(p >= self.config.threshold) if isinstance(p, float) else p >= self.config.threshold

    def evaluate(self, traces: Any, labels: Any) -> dict[str, Any]:
        """:func:`classification_metrics` of :meth:`predict` against ``labels`` (True = moved)."""
        return classification_metrics(self.predict(traces), labels)

    # -- training -----------------------------------------------------------------------------------------
    def _train(self, windows: list[np.ndarray], labels: np.ndarray, epochs: int, lr: float) -> list[float]:
        """Minibatch Adam on the multiple-instance loss (BCE of each trace's max window logit)."""
        c = self.config
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        y_all = np.asarray(labels, dtype=np.float32)
        n = len(windows)
        frac = float(y_all.mean()) if n else 0.5
        # Class-balanced weights: a set with few stays (a good tip) must not teach "always moved".
        w_pos = 0.5 / frac if 0 < frac < 1 else 1.0
        w_neg = 0.5 / (1 - frac) if 0 < frac < 1 else 1.0
        w_pos, w_neg = min(w_pos, 10.0), min(w_neg, 10.0)
        lengths = np.array([len(w) for w in windows])
        losses = []
        self.model.train()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(_torch_seed(self._rng))  # dropout masks from the classifier's own stream
            for _ in range(int(epochs)):
                order = self._rng.permutation(n)
                tot = 0.0
                for s in range(0, n, c.batch_size):
                    idx = order[s:s + c.batch_size]
                    k = lengths[idx]
                    x = torch.from_numpy(np.concatenate([windows[i] for i in idx]))
                    owner = torch.from_numpy(np.repeat(np.arange(len(idx)), k))
                    logit_w = self.model(x)
                    if int(k.max()) == 1:
                        logit = logit_w
                    else:
                        logit = torch.full((len(idx),), -torch.inf).scatter_reduce(0, owner, logit_w, "amax")
                    y = torch.from_numpy(y_all[idx])
                    weight = torch.where(y > 0.5, torch.tensor(w_pos), torch.tensor(w_neg))
                    loss = nn.functional.binary_cross_entropy_with_logits(logit, y, weight=weight)
                    self.optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    self.optimizer.step()
                    tot += float(loss.detach()) * len(idx)
                    self.n_trained += len(idx)
                losses.append(tot / max(n, 1))
        self.model.eval()
        return losses

    def _remember(self, windows: list[np.ndarray], labels: np.ndarray) -> None:
        """Reservoir sampling into the memory used by :meth:`update`."""
        m = self.config.memory_size
        for w, y in zip(windows, labels):
            self._mem_seen += 1
            if len(self._mem_x) < m:
                self._mem_x.append(w)
                self._mem_y.append(bool(y))
            else:
                j = int(self._rng.integers(self._mem_seen))
                if j < m:
                    self._mem_x[j], self._mem_y[j] = w, bool(y)

    def fit(self, traces: Any, labels: Any | None = None, *, epochs: int | None = None) -> dict[str, Any]:
        """Pretrain on labelled traces (a :class:`~atomlib.classifier_data.TraceDataset`, or traces and labels).

        Returns ``{"loss_per_epoch": [...], "n_traces": n}``. The traces also seed the memory of
        :meth:`update`.
        """
        if isinstance(traces, TraceDataset):
            traces, labels = traces.traces, traces.labels
        if labels is None:
            raise ValueError("fit needs labels (or a TraceDataset)")
        windows, single = self.prepare(traces)
        if single:
            windows = windows[:1]
        y = check_labels(labels, len(windows))
        losses = self._train(windows, y, self.config.epochs if epochs is None else epochs, self.config.learning_rate)
        self._remember(windows, y)
        return {"loss_per_epoch": losses, "n_traces": len(windows)}

    def update(self, traces: Any, labels: Any, *, epochs: int | None = None) -> dict[str, Any]:
        """Continued training on new labelled traces (during RL: the traces whose scan gave a label).

        The new traces are mixed with ``replay_ratio`` times as many remembered ones (pretraining and earlier
        updates): the labelled traces of an RL run are skewed (a good agent moves the adatom almost every
        time, with long hop chains), and fine-tuning on them alone erodes what the classifier knows about
        short moves (measured in ``benchmarks/measure_scan_policy_training.py``). Returns the loss per epoch.
        """
        windows, single = self.prepare(traces)
        y = check_labels(labels if not single else np.atleast_1d(labels), len(windows))
        k = min(len(self._mem_x), self.config.replay_ratio * len(windows))
        if k:
            pick = self._rng.choice(len(self._mem_x), size=k, replace=False)
            mix_w = windows + [self._mem_x[i] for i in pick]
            mix_y = np.concatenate([y, np.array([self._mem_y[i] for i in pick])])
        else:
            mix_w, mix_y = windows, y
        losses = self._train(mix_w, mix_y, self.config.update_epochs if epochs is None else epochs,
                             self.config.update_learning_rate)
        self._remember(windows, y)
        self.n_updates += 1
        return {"loss_per_epoch": losses, "n_new": len(windows), "n_replayed": k}

    # -- checkpoints --------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, *, include_memory: bool = True) -> Path:
        """Write config, weights, optimizer state and (by default) the replay memory to ``path``.

        A torch file without pickled code, written atomically (:func:`~atomlib.data.store.atomic_write`). The
        memory (float16, ~4 MB for 1024 traces) lets a loaded classifier continue training without forgetting its
        pretraining.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        blob: dict[str, Any] = {"format": _FORMAT, "version": _FORMAT_VERSION, "config": asdict(self.config),
                                "state_dict": self.model.state_dict(), "n_trained": self.n_trained,
                                "n_updates": self.n_updates,
                                # Adam's moments: continued training after a load takes the same steps it
                                # would have taken in the same process
                                "optimizer": self.optimizer.state_dict()}
        if include_memory and self._mem_x:
            blob["memory"] = {
                "windows": torch.from_numpy(np.concatenate(self._mem_x).astype(np.float16)),
                "counts": torch.tensor([len(w) for w in self._mem_x]),
                "labels": torch.tensor(self._mem_y),
                "seen": self._mem_seen,
            }
        atomic_write(path, lambda f: torch.save(blob, f), durable=False)
        return path

    @staticmethod
    def _read(path: str | os.PathLike) -> dict[str, Any]:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no classifier file at {path}")
        data = read_regular_file(path, CLASSIFIER_MAX_BYTES, "classifier file")  # no FIFO, device or huge file
        try:
            blob = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)  # never unpickle code
        except Exception as exc:  # noqa: BLE001 - any failure to read (zip, pickle, EOF) means the same to the user
            raise ValueError(f"{path} is not a readable classifier file: {exc}") from None
        if not isinstance(blob, dict) or blob.get("format") != _FORMAT:
            raise ValueError(
                f"{path} is not an atomlib classifier file (no format tag {_FORMAT!r}); a bare state dict, such as "
                "the paper's published atom_move_detector checkpoints (stride 4, one channel), has a different "
                "architecture and cannot be loaded"
            )
        if blob.get("version") != _FORMAT_VERSION:
            raise ValueError(f"{path} has classifier file version {blob.get('version')!r}; this atomlib reads {_FORMAT_VERSION}")
        return blob

    @classmethod
    def load(cls, path: str | os.PathLike, *, seed: int | None = 0) -> MovementClassifier:
        """A classifier with the config and weights stored at ``path``."""
        blob = cls._read(path)
        known = {f.name for f in fields(ClassifierConfig)}
        unknown = set(blob["config"]) - known
        if unknown:
            raise ValueError(f"{path}: unknown config fields {sorted(unknown)}")
        clf = cls(ClassifierConfig(**blob["config"]), seed=seed)
        clf._load_state(blob, path)
        return clf

    def load_weights(self, path: str | os.PathLike) -> None:
        """Load weights saved from a classifier with the same architecture; a mismatch raises naming it."""
        blob = self._read(path)
        arch = ("input_samples", "channels", "kernel", "stride", "pool_kernel", "pool_stride")
        diff = {k: (blob["config"].get(k), getattr(self.config, k)) for k in arch
                if blob["config"].get(k) != getattr(self.config, k)}
        if diff:
            desc = ", ".join(f"{k}: file {a!r} vs this {b!r}" for k, (a, b) in diff.items())
            raise ValueError(f"{path} holds a classifier of another architecture ({desc})")
        self._load_state(blob, path)

    def _load_state(self, blob: dict[str, Any], path: Any) -> None:
        try:
            self.model.load_state_dict(blob["state_dict"])
        except RuntimeError as exc:
            raise ValueError(f"{path}: weights do not fit the architecture: {exc}") from None
        self.model.eval()
        self.n_trained = int(blob.get("n_trained", 0))
        self.n_updates = int(blob.get("n_updates", 0))
        if blob.get("optimizer") is not None:
            try:
                self.optimizer.load_state_dict(blob["optimizer"])
            except (ValueError, KeyError, RuntimeError) as exc:
                raise ValueError(f"{path}: optimizer state does not fit: {exc}") from None
        mem = blob.get("memory")
        if mem is not None:
            w = mem["windows"].float().numpy()
            splits = np.cumsum(mem["counts"].numpy())[:-1]
            self._mem_x = [a.copy() for a in np.split(w, splits)]
            self._mem_y = [bool(v) for v in mem["labels"].numpy()]
            self._mem_seen = int(mem["seen"])

    # -- pickling -----------------------------------------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        # Weights and Adam's moments as numpy arrays (:mod:`atomlib.torch_state`): a pickled classifier (inside
        # a checkpoint's env, with the scan policy) is then the same bytes in two identical runs, and unpickles
        # without any torch class.
        state = dict(self.__dict__)
        state["model"] = state_to_arrays(self.model.state_dict())
        state["model_training"] = self.model.training
        state["optimizer"] = state_to_arrays(self.optimizer.state_dict())
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        training = state.pop("model_training")
        with torch.random.fork_rng(devices=[]):  # the fresh layers' initial draws must not move torch's generator
            model = MovementCNN(state["config"])
        model.load_state_dict(state_to_tensors(state["model"]))
        model.train(training)
        optimizer = torch.optim.Adam(model.parameters(), lr=state["config"].learning_rate)
        optimizer.load_state_dict(state_to_tensors(state["optimizer"]))
        state.update(model=model, optimizer=optimizer)  # same keys, same order: a re-pickle gives the same bytes
        self.__dict__.update(state)

    def __repr__(self) -> str:
        return f"MovementClassifier(channels={self.config.channels}, trained on {self.n_trained} traces)"


# -- pretraining ---------------------------------------------------------------------------------------------
def pretrain_classifier(
    dataset: TraceDataset | None = None,
    *,
    n_traces: int = 10_000,
    tips: Sequence[Any] = ("tip1", "tip2", "tip3"),
    config: ClassifierConfig | None = None,
    seed: int = 0,
    test_fraction: float = 0.1,
) -> tuple[MovementClassifier, dict[str, Any]]:
    """Pretrain the CNN on an earlier experiment's traces: ``dataset`` (e.g. the published ones) or, by
    default, ``n_traces`` simulated by :func:`~atomlib.classifier_data.simulate_labelled_traces` over ``tips``.

    Holds out ``test_fraction`` of the traces and returns the classifier with a report: training losses and
    the held-out accuracy/TPR/TNR, overall and per tip condition.
    """
    if dataset is None:
        dataset = simulate_labelled_traces(n_traces, tips=tips, seed=seed)
    train, test = dataset.split(test_fraction, seed=seed)
    clf = MovementClassifier(config, seed=seed)
    hist = clf.fit(train)
    pred = clf.predict(test.traces)
    report: dict[str, Any] = {"train": hist, "test": classification_metrics(pred, test.labels), "per_tip": {},
                              "source": dataset.meta.get("source")}
    if test.tips is not None:
        for t in np.unique(test.tips):
            m = test.tips == t
            report["per_tip"][str(t)] = classification_metrics(pred[m], test.labels[m])
    return clf, report


def load_or_pretrain(path: str | os.PathLike | None, *, n_traces: int = 10_000, seed: int = 0
                     ) -> tuple[MovementClassifier, dict[str, Any]]:
    """The classifier saved at ``path`` if there is one, else a fresh :func:`pretrain_classifier` run on
    ``n_traces`` simulated traces (saved to ``path`` when given). Returns it with a note of which happened
    (``{"loaded": path}`` or the pretraining's ``n_traces`` and held-out metrics)."""
    if path and Path(path).is_file():
        return MovementClassifier.load(path), {"loaded": str(path)}
    clf, rep = pretrain_classifier(n_traces=n_traces, seed=seed)
    if path:
        clf.save(path)
    return clf, {"n_traces": int(n_traces), "held_out": rep["test"]}

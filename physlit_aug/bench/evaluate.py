"""Accuracy of a classifier on a relit benchmark: what ``physlit-aug bench eval`` runs.

The data is the output of :func:`physlit_aug.bench.build_relit_set` (``severity_<s>/`` folders,
each an ``ImageFolder`` tree) and optionally the clean source folder. Classes are the sorted
names of the first-level folders (``torchvision.datasets.ImageFolder`` convention), taken from the
clean folder when given (it mirrors the training classes), else from the union over severities.

Per severity ``s`` the report gives the accuracy, the error ``err_s = 1 - acc_s`` and, with a
clean set, the relative error increase ``(err_s - err_clean) / err_clean`` and its mean over
severities: the "relative mCE" of Hendrycks & Dietterich (2019, "Benchmarking Neural Network
Robustness to Common Corruptions and Perturbations", ICLR), normalised by the model's own clean
error instead of AlexNet's, since there is no reference model for relighting.

Models are built without any download: ``torchvision:NAME`` (random init via
``torchvision.models.get_model(NAME, weights=None, num_classes=...)``) or
``python:module:function`` (a factory of your own), then a local state dict is loaded with
``torch.load(weights_only=True)``, which never runs code from the file.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from physlit_aug._version import __version__
from physlit_aug.bench.build import SEVERITY_FOLDER
from physlit_aug.datasets import IMAGE_SUFFIXES, ImageFiles
from physlit_aug.estimators.base import sha256_file

IMAGENET_MEAN = (0.485, 0.456, 0.406)
"""Per-channel mean of ImageNet training images (torchvision's normalisation)."""

IMAGENET_STD = (0.229, 0.224, 0.225)
"""Per-channel standard deviation of ImageNet training images."""

CROP_FRACTION = 0.875
"""Default crop / resize ratio (224 of 256, the usual ImageNet evaluation)."""

REPORT_FORMAT = 1
"""Version of the JSON report layout."""

_SEVERITY_PATTERN = re.compile(SEVERITY_FOLDER.format(r"(\d+)") + "$")
_STATE_DICT_KEYS = ("state_dict", "model", "model_state_dict")
_DDP_PREFIX = "module."


@dataclass(frozen=True)
class Preprocess:
    """Resize the shorter side to ``resize``, center-crop ``size``, normalise by ``mean``/``std``.

    Example:
        >>> Preprocess(size=8)(torch.zeros(3, 20, 12, dtype=torch.uint8)).shape
        torch.Size([3, 8, 8])
    """

    size: int = 224
    resize: int | None = None
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    def __post_init__(self) -> None:
        if self.size < 1 or (self.resize is not None and self.resize < 1):
            raise ValueError(f"size and resize must be positive, got {self.size}, {self.resize}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ValueError(f"mean and std need 3 values each (std > 0), got {self.mean}, "
                             f"{self.std}")

    @property
    def resize_to(self) -> int:
        return self.resize if self.resize is not None else round(self.size / CROP_FRACTION)

    def __call__(self, image: Tensor) -> Tensor:
        """``(3,H,W)`` uint8 -> ``(3,size,size)`` float normalised."""
        from torchvision.transforms.v2 import functional as F

        image = F.resize(image, [self.resize_to], antialias=True)
        image = F.center_crop(image, [self.size, self.size])
        return F.normalize(image.float() / 255.0, list(self.mean), list(self.std))


def class_folders(root: str | Path) -> list[str]:
    """Sorted names of the first-level folders of ``root`` that hold images (ImageFolder)."""
    root = Path(root)
    return sorted(entry.name for entry in root.iterdir() if entry.is_dir()
                  and any(p.suffix.lower() in IMAGE_SUFFIXES for p in entry.rglob("*")))


class ClassifiedImages(Dataset):
    """The images of an ``ImageFolder`` tree, preprocessed, with class indices from ``classes``."""

    def __init__(self, root: str | Path, classes: Sequence[str], preprocess: Preprocess) -> None:
        self.files = ImageFiles(root)
        self.preprocess = preprocess
        index = {name: i for i, name in enumerate(classes)}
        self.targets: list[int] = []
        for path in self.files.files:
            parts = path.relative_to(self.files.root).parts
            if len(parts) < 2:
                raise ValueError(f"{path} is not inside a class folder; {root} must be an "
                                 "ImageFolder tree (<root>/<class>/<image>)")
            if parts[0] not in index:
                raise ValueError(f"{path}: class folder {parts[0]!r} is not among the "
                                 f"{len(classes)} classes {list(classes)[:10]}...")
            self.targets.append(index[parts[0]])

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> tuple[Tensor, int]:
        image, _ = self.files[i]
        return self.preprocess(image), self.targets[i]


def benchmark_classes(data_root: str | Path, clean: str | Path | None = None,
                      severities: Sequence[int] | None = None) -> list[str]:
    """Class names in index order: the clean folder's classes, else the union over severities."""
    if clean is not None:
        if not Path(clean).is_dir():
            raise FileNotFoundError(f"clean folder {clean} does not exist")
        classes = class_folders(clean)
    else:
        found = severity_folders(data_root)
        chosen = found if severities is None else {s: found[s] for s in severities if s in found}
        classes = sorted({name for folder in chosen.values() for name in class_folders(folder)})
    if not classes:
        raise ValueError(f"no class folders with images under {clean or data_root} (expected an "
                         "ImageFolder tree <root>/<class>/<image>)")
    return classes


def severity_folders(data_root: str | Path) -> dict[int, Path]:
    """``{severity: folder}`` for the ``severity_<s>`` folders of a built benchmark."""
    root = Path(data_root)
    if not root.is_dir():
        raise FileNotFoundError(f"benchmark folder {root} does not exist")
    found = {int(match.group(1)): entry for entry in root.iterdir()
             if entry.is_dir() and (match := _SEVERITY_PATTERN.match(entry.name))}
    return dict(sorted(found.items()))


@dataclass(frozen=True)
class SetResult:
    """Accuracy on one image set."""

    correct: int
    total: int

    @property
    def accuracy(self) -> float:
        return self.correct / self.total

    @property
    def error(self) -> float:
        return 1.0 - self.accuracy


@dataclass(frozen=True)
class BenchReport:
    """Accuracies per severity (and on the clean set), with the relative error increase.

    Attributes:
        classes: class names in index order.
        severities: ``{severity: SetResult}``.
        clean: result on the clean set, or None.
        true_shift: result on a set under a real lighting change (same images or scenes, not
            relit by this library), or None; see :mod:`physlit_aug.bench.agreement`.
        info: free-form description (model, paths, preprocessing).
    """

    classes: list[str]
    severities: dict[int, SetResult]
    clean: SetResult | None = None
    info: dict[str, Any] = field(default_factory=dict)
    true_shift: SetResult | None = None

    def relative_error_increase(self, severity: int) -> float | None:
        """``(err_s - err_clean) / err_clean``; None without a clean set or when it is 0."""
        if self.clean is None or self.clean.error == 0.0:
            return None
        return (self.severities[severity].error - self.clean.error) / self.clean.error

    @property
    def mean_accuracy(self) -> float:
        return sum(r.accuracy for r in self.severities.values()) / len(self.severities)

    @property
    def mean_relative_error_increase(self) -> float | None:
        """Mean over severities of :meth:`relative_error_increase` (relative mCE style)."""
        values = [self.relative_error_increase(s) for s in self.severities]
        if any(v is None for v in values):
            return None
        return math.fsum(v for v in values if v is not None) / len(values)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able report (severity keys are strings, as JSON requires)."""
        clean = None if self.clean is None else {
            "accuracy": self.clean.accuracy, "error": self.clean.error,
            "correct": self.clean.correct, "n": self.clean.total}
        per_severity = {}
        for severity, result in self.severities.items():
            per_severity[str(severity)] = {
                "accuracy": result.accuracy, "error": result.error,
                "correct": result.correct, "n": result.total,
                "accuracy_drop": None if self.clean is None
                else self.clean.accuracy - result.accuracy,
                "relative_error_increase": self.relative_error_increase(severity),
            }
        true_shift = None if self.true_shift is None else {
            "accuracy": self.true_shift.accuracy, "error": self.true_shift.error,
            "correct": self.true_shift.correct, "n": self.true_shift.total,
            "accuracy_drop": None if self.clean is None
            else self.clean.accuracy - self.true_shift.accuracy}
        return {
            "format": REPORT_FORMAT,
            "version": __version__,
            **self.info,
            "classes": self.classes,
            "clean": clean,
            "severities": per_severity,
            "mean_accuracy": self.mean_accuracy,
            "mean_relative_error_increase": self.mean_relative_error_increase,
            "true_shift": true_shift,
            "note": "relative_error_increase = (err_s - err_clean) / err_clean, None when "
                    "err_clean is 0 or no clean set was given",
        }


def _check_logits(logits: Tensor, num_classes: int) -> None:
    if logits.ndim != 2 or logits.shape[1] != num_classes:
        raise ValueError(f"the model returned logits of shape {tuple(logits.shape)}, expected "
                         f"(batch, {num_classes}) for the {num_classes} class folders of the data")


def set_accuracy(model: nn.Module | Callable[[Tensor], Tensor], dataset: ClassifiedImages,
                 num_classes: int, batch_size: int = 32, device: torch.device | str = "cpu",
                 num_workers: int = 0, progress: bool = True, desc: str = "eval") -> SetResult:
    """Top-1 accuracy of ``model`` on ``dataset``."""
    from tqdm import tqdm

    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    correct = total = 0
    with torch.inference_mode():
        for images, targets in tqdm(loader, desc=desc, unit="batch", disable=not progress):
            logits = model(images.to(device))
            if not isinstance(logits, Tensor):  # e.g. torchvision's InceptionOutputs
                logits = logits[0]
            _check_logits(logits, num_classes)
            correct += int((logits.argmax(dim=1).cpu() == targets).sum())
            total += int(targets.numel())
    return SetResult(correct=correct, total=total)


def _model_device(model: object) -> torch.device:
    if isinstance(model, nn.Module):
        for tensor in (*model.parameters(), *model.buffers()):
            return tensor.device
    return torch.device("cpu")


def evaluate(model: nn.Module | Callable[[Tensor], Tensor], data_root: str | Path,
             clean: str | Path | None = None, severities: Sequence[int] | None = None,
             classes: Sequence[str] | None = None, batch_size: int = 32,
             device: torch.device | str | None = None, preprocess: Preprocess | None = None,
             num_workers: int = 0, progress: bool = True,
             info: dict[str, Any] | None = None,
             true_shift: str | Path | None = None) -> BenchReport:
    """Accuracy of ``model`` per severity of a relit benchmark (and on the clean set).

    Args:
        model: a classifier taking a normalised ``(B,3,size,size)`` batch to ``(B, classes)``
            logits (set to eval mode during the call, then restored).
        data_root: output folder of :func:`physlit_aug.bench.build_relit_set`.
        clean: the clean source folder (ImageFolder tree), for the relative error increase.
        severities: which severities to evaluate (default: every ``severity_<s>`` folder).
        classes: class names in the model's index order (default: sorted folder names).
        batch_size: images per forward pass.
        device: where the model runs (default: the device of its parameters).
        preprocess: resize, crop and normalisation (default :class:`Preprocess`\\ ``()``).
        num_workers: DataLoader workers.
        progress: show tqdm progress bars.
        info: extra fields for the report (model name, weights).
        true_shift: an ImageFolder tree of the same classes under a real lighting change (a
            re-render or re-photograph), evaluated too, for :func:`~physlit_aug.bench.
            agreement.rank_agreement` over several models.

    Returns:
        A :class:`BenchReport`.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    found = severity_folders(data_root)
    if severities is None:
        if not found:
            raise FileNotFoundError(f"no severity_<s> folders in {data_root}; build it with "
                                    "`physlit-aug bench build`")
        severities = list(found)
    missing = [s for s in severities if s not in found]
    if missing:
        raise FileNotFoundError(f"{data_root} has no folder for severities {missing} (found "
                                f"{list(found)})")
    classes = list(classes) if classes is not None else benchmark_classes(data_root, clean,
                                                                          severities)
    preprocess = preprocess if preprocess is not None else Preprocess()
    device = torch.device(device) if device is not None else _model_device(model)

    training = isinstance(model, nn.Module) and model.training
    if isinstance(model, nn.Module):
        model.to(device).eval()

    def run(root: Path, desc: str) -> SetResult:
        dataset = ClassifiedImages(root, classes, preprocess)
        return set_accuracy(model, dataset, len(classes), batch_size, device, num_workers,
                            progress, desc)

    try:
        clean_result = None if clean is None else run(Path(clean), "clean")
        results = {s: run(found[s], f"severity {s}") for s in sorted(severities)}
        shift_result = None if true_shift is None else run(Path(true_shift), "true shift")
    finally:
        if isinstance(model, nn.Module):
            model.train(training)
    details = {"data": str(data_root), "clean_data": None if clean is None else str(clean),
               "true_shift_data": None if true_shift is None else str(true_shift),
               "preprocess": {"size": preprocess.size, "resize": preprocess.resize_to,
                              "mean": list(preprocess.mean), "std": list(preprocess.std)},
               **(info or {})}
    return BenchReport(classes=classes, severities=results, clean=clean_result, info=details,
                       true_shift=shift_result)


def save_report_json(report: BenchReport, path: str | Path) -> Path:
    """Write ``report.as_dict()`` as indented JSON (atomically: temporary file, then rename)."""
    from physlit_aug.files import atomic_write_bytes

    text = json.dumps(report.as_dict(), indent=2) + "\n"
    return atomic_write_bytes(path, text.encode())


def plot_report(report: BenchReport, path: str | Path, title: str | None = None) -> Path:
    """Accuracy against severity (clean set as severity 0) as an image file; needs matplotlib."""
    try:
        from matplotlib.figure import Figure
    except ImportError as error:
        raise ImportError("the benchmark plot needs matplotlib: pip install matplotlib (or "
                          "physlit-aug[dev]), or skip the plot (--no-plot)") from error
    severities = list(report.severities)
    accuracies = [report.severities[s].accuracy for s in severities]
    figure = Figure(figsize=(5.0, 3.5), layout="constrained")
    axes = figure.add_subplot()
    if report.clean is not None:
        axes.plot([0, *severities], [report.clean.accuracy, *accuracies], "o-", color="C0")
        axes.axhline(report.clean.accuracy, color="C0", linestyle=":", linewidth=1,
                     label=f"clean {report.clean.accuracy:.3f}")
        axes.legend(loc="lower left")
    else:
        axes.plot(severities, accuracies, "o-", color="C0")
    axes.set_xticks([0, *severities] if report.clean is not None else severities)
    axes.set_xlabel("relighting severity (0 = clean)")
    axes.set_ylabel("top-1 accuracy")
    axes.set_ylim(0.0, 1.0)
    axes.grid(alpha=0.3)
    axes.set_title(title or str(report.info.get("model", "model")), fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    return path


def _call_factory(factory: Callable[..., Any], num_classes: int) -> Any:
    try:
        parameters = list(inspect.signature(factory).parameters.values())
    except (TypeError, ValueError):  # builtins without a signature
        parameters = []
    takes = any(p.name == "num_classes" or p.kind is inspect.Parameter.VAR_KEYWORD
                for p in parameters)
    return factory(num_classes=num_classes) if takes else factory()


def build_model(spec: str, num_classes: int) -> nn.Module:
    """A model from ``torchvision:NAME`` (random init, no download) or ``python:module:function``.

    A ``python:`` factory is called with ``num_classes=`` when it accepts that argument.

    Example:
        >>> build_model("torchvision:resnet18", num_classes=3).fc.out_features
        3
    """
    kind, _, rest = spec.partition(":")
    if kind == "torchvision" and rest:
        import torchvision

        available = torchvision.models.list_models()
        if rest not in available:
            close = difflib.get_close_matches(rest, available, n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ValueError(f"unknown torchvision model {rest!r}{hint} (see "
                             "torchvision.models.list_models())")
        return torchvision.models.get_model(rest, weights=None, num_classes=num_classes)
    if kind == "python" and rest.count(":") == 1:
        module_name, attribute = rest.split(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as error:
            raise ValueError(f"--model {spec}: cannot import module {module_name!r} ({error}); "
                             "is it on PYTHONPATH?") from error
        factory = getattr(module, attribute, None)
        if not callable(factory):
            raise ValueError(f"--model {spec}: module {module_name!r} has no callable "
                             f"{attribute!r}")
        model = _call_factory(factory, num_classes)
        if not isinstance(model, nn.Module):
            raise TypeError(f"--model {spec}: the factory returned {type(model).__name__}, "
                            "expected a torch.nn.Module")
        return model
    raise ValueError(f"model must be 'torchvision:NAME' or 'python:module:function', got "
                     f"{spec!r}")


def load_weights(model: nn.Module, path: str | Path) -> nn.Module:
    """Load a local state dict into ``model`` (``torch.load(weights_only=True)``; strict).

    Accepts a plain state dict, one nested under ``state_dict``/``model``/``model_state_dict``,
    and the ``module.`` prefix that ``DistributedDataParallel`` adds.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist (this command never "
                                "downloads weights; pass a local state dict)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise ValueError(f"cannot load {path} with torch.load(weights_only=True) (only tensors "
                         f"and plain containers are accepted, no code is run): {error}") from error
    for key in _STATE_DICT_KEYS:
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
            break
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise ValueError(f"{path} does not hold a state dict (a mapping of names to tensors)")
    if state and all(k.startswith(_DDP_PREFIX) for k in state):
        state = {k[len(_DDP_PREFIX):]: v for k, v in state.items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        raise ValueError(f"weights {path} do not fit the model: {error}") from error
    return model


def load_model(spec: str, weights: str | Path | None, num_classes: int) -> nn.Module:
    """:func:`build_model` then :func:`load_weights`; ``torchvision:`` models need weights."""
    if weights is None and spec.startswith("torchvision:"):
        raise ValueError("torchvision models need --weights PATH (a local state dict); their "
                         "random initialisation measures nothing, and nothing is downloaded")
    if weights is not None and not Path(weights).is_file():  # fail before building the model
        raise FileNotFoundError(f"weights file {weights} does not exist (this command never "
                                "downloads weights; pass a local state dict)")
    model = build_model(spec, num_classes)
    if weights is not None:
        load_weights(model, weights)
    return model


def model_info(spec: str, weights: str | Path | None) -> dict[str, Any]:
    """Report fields that identify a model: its spec, weights path and weights SHA-256."""
    return {"model": spec, "weights": None if weights is None else str(weights),
            "weights_sha256": None if weights is None else sha256_file(weights)}

"""What ``--resume`` may change: the rules that refuse another run's ``last.pt``.

A resumed run must be the one that wrote the checkpoint: the same training
recipe (but for :data:`RESUME_MAY_CHANGE`), augmentation, window, split
configuration and (seed, batch) keys of every split.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Final

from model_export.augment import AugmentConfig

if TYPE_CHECKING:  # train imports this module
    from model_export.train import TrainConfig

# TrainConfig fields that ``--resume`` may change; any other change would make
# the checkpoint's recipe wrong for the epochs already run. ``epochs`` sets the
# length of the cosine schedule, so a resume with another count follows the
# new schedule from its epoch on (the recipe records the final count), which
# is not the uninterrupted run of either length; ``patience`` and ``threads``
# change nothing already run.
RESUME_MAY_CHANGE: frozenset[str] = frozenset({"epochs", "patience", "threads"})
# Keys of the last ``info["data"]`` entry that a resumed run must share: its
# scenario and data-set seeds, and the (seed, batch) keys of each split.
# Another split would move batches already trained on, or used for model
# selection, into the test split.
RESUME_SAME_DATA: tuple[str, ...] = ("scenario", "seeds", "train_keys", "val_keys", "test_keys")
# The train flag behind a setting that is only known once the data are loaded,
# so that the refusal names what to change.
_RESUME_FLAGS: Final = {
    "info.window_px": "--window",
    "augment_config.extra_read_noise_adu": "--extra-noise (as read noise, ADU)",
}


def _first_difference(had: Any, want: dict[str, Any], fields: list[str]) -> str | None:
    """``"field had, not want"`` for the first of ``fields`` that differs, else None."""
    had = had if isinstance(had, dict) else {}
    for name in fields:
        if had.get(name) != want.get(name):
            return f"{name} {had.get(name)!r}, not {want.get(name)!r}"
    return None


def resume_conflict(
    last: dict[str, Any],
    *,
    config: TrainConfig,
    augment_config: AugmentConfig | None = None,
    info: dict[str, Any] | None = None,
) -> str | None:
    """Why the checkpoint ``last`` cannot be resumed with these settings (None: it can).

    Parameters
    ----------
    last
        A checkpoint of :func:`~model_export.train.train` (``last.pt``).
    config
        The resuming run's training configuration; only the fields in
        :data:`RESUME_MAY_CHANGE` may differ.
    augment_config
        Its augmentation (must be the same), if known.
    info
        Its provenance (:func:`~model_export.train.train`'s ``info``): the window,
        the split configuration and every split's (seed, batch) keys must be
        the same, if known.

    Returns
    -------
    ``"<what> <had>, not <wanted>"`` naming the first difference, or None.
    """
    want = config.model_dump(mode="json")
    fields = [f for f in want if f not in RESUME_MAY_CHANGE]
    diff = _first_difference(last.get("train_config"), want, fields)
    if diff is not None:
        return f"train_config.{diff}"
    if augment_config is not None:
        want = augment_config.model_dump(mode="json")
        diff = _first_difference(_with_defaults(last.get("augment_config")), want, list(want))
        if diff is not None:
            return _with_flag(f"augment_config.{diff}")
    if info is not None:
        had_info = last.get("info", {})
        diff = _first_difference(had_info, info, ["window_px"])
        if diff is not None:
            return _with_flag(f"info.{diff}")
        want = info["split_config"]
        diff = _first_difference(had_info.get("split_config"), want, list(want))
        if diff is not None:
            return f"info.split_config.{diff}"
        had_data, want_data = had_info.get("data") or [{}], info["data"]
        for key in RESUME_SAME_DATA:
            if had_data[-1].get(key) != want_data[-1].get(key):
                hint = " (--scenario)" if key == "scenario" else ""
                return f"another data set or batch split (info.data.{key} differs){hint}"
    return None


def _with_defaults(augment: Any) -> Any:
    """A checkpoint's augmentation with the defaults of fields added since it was written."""
    if not isinstance(augment, dict):
        return augment
    try:
        return AugmentConfig.model_validate(augment).model_dump(mode="json")
    except ValueError:  # pydantic's ValidationError: compare what is there
        return augment


def _with_flag(difference: str) -> str:
    """``difference`` with the train flag that sets it, where one does."""
    name = difference.split(" ", 1)[0]
    flag = _RESUME_FLAGS.get(name)
    return f"{difference} ({flag})" if flag else difference

"""What the regressors are trained on (emg2pose's `config/base.yaml` `loss_weights`):
for joint angles L1 (the angular MAE, rad) + 0.01 x the mean fingertip distance (mm) of
UmeTrack's hand (`e2t.hand.umetrack.fingertips_torch`, from the user's emg2pose
checkout: `emg2pose=` / ``E2T_EMG2POSE``; without one, L1 alone, and the run says so);
for controls L1 (`control_loss="mse"`: mean squared error). Only the task's valid
samples count (IK-failure and tendon-validity masks; for a tracking network a window
starting in an IK failure not at all, `initial_pose_mask`). `loss_for` picks a task's
loss, `task_loss` computes it on a batch."""

from __future__ import annotations

import dataclasses

from e2t.errors import TrainError
from e2t.learn.tasks import Task

FINGERTIP_STRIDE = 40  # emg2pose computes the fingertips on every 40th sample (LandmarkDistances)


@dataclasses.dataclass
class Loss:
    """What a task is trained on: `control` ("l1" or "mse") for muscle controls; for
    joint angles L1 + `fingertip_weight` x the mean fingertip distance of `hand` (a
    `e2t.hand.umetrack.HandModel`; None: L1 alone). `note` says which, for the run's log."""

    control: str = "l1"
    fingertip_weight: float = 0.0
    hand: object = None
    note: str = ""
    cache: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"control": self.control, "fingertip_weight": self.fingertip_weight if self.hand is not None else 0.0, "note": self.note}


def loss_for(t: Task, *, control_loss: str = "l1", fingertip_weight: float = 0.01, emg2pose: str | None = None) -> Loss:
    """The loss of task `t` as emg2pose trains it; the hand model read from `emg2pose`
    (a checkout; default ``$E2T_EMG2POSE``) when the target is joint angles."""
    if control_loss not in ("l1", "mse"):
        raise TrainError(f"control_loss must be 'l1' or 'mse', got {control_loss!r}")
    if t.bounded:
        return Loss(control=control_loss, note=f"controls: {'L1' if control_loss == 'l1' else 'mean squared error'}")
    if not fingertip_weight:
        return Loss(control=control_loss, note="joint angles: L1 (fingertip term off)")
    from e2t.hand.umetrack import default_checkout, load_hand_model
    from e2t.errors import HandModelError

    path = emg2pose or default_checkout()
    if path is None:
        return Loss(control=control_loss, note="joint angles: L1 alone (no emg2pose checkout for UmeTrack's hand: pass emg2pose= / --emg2pose or set E2T_EMG2POSE for emg2pose's + 0.01 x fingertip distance)")
    try:
        hand = load_hand_model(path)
    except HandModelError as e:
        raise TrainError(f"the fingertip loss needs UmeTrack's hand model: {e}") from None
    return Loss(control=control_loss, fingertip_weight=float(fingertip_weight), hand=hand, note=f"joint angles: L1 + {fingertip_weight:g} x fingertip distance (mm, UmeTrack's hand from {hand.path})")


def fingertip_distance(torch, loss: Loss, pred, target, mask):
    """emg2pose's `fingertip_distance`: the mean Euclidean distance (mm) between the
    fingertips of the predicted and the true angles, on every 40th sample that the mask
    keeps."""
    from e2t.hand.umetrack import fingertips_torch

    sl = slice(None, None, FINGERTIP_STRIDE)
    m = mask[:, sl].to(torch.bool)
    if not bool(m.any()):
        return pred.new_zeros(())
    p = pred[:, :, sl].float().transpose(1, 2)[m]  # (frames, 20)
    y = torch.nan_to_num(target[:, :, sl].float()).transpose(1, 2)[m]
    d = fingertips_torch(loss.hand, p, cache=loss.cache) - fingertips_torch(loss.hand, y, cache=loss.cache)
    return torch.linalg.norm(d, dim=-1).mean()


def initial_pose_mask(mask, needs_initial_pose: bool):
    """emg2pose's `update_ik_failure_mask`: for a network started from the true pose at
    its first output sample (`needs_initial_pose`), a window whose first output sample
    is an IK failure counts for nothing (its start is no pose); `mask` (N, L), from the
    first output sample on, torch or numpy. e2t's windows lie in valid runs, so this
    changes nothing on them; emg2pose's may start in a failure."""
    return mask & mask[:, :1] if needs_initial_pose else mask


def task_loss(torch, t: Task, pred, target, mask, loss: Loss | None = None):
    """The loss of task `t` (`loss`: what `loss_for` gave; None: L1) on predictions and
    targets (N, C, L) over the samples `mask` (N, L) keeps; `torch`: the module."""
    loss = loss or Loss()
    m = mask[:, None, :].to(torch.bool)
    d = torch.where(m, pred.float() - target.float(), torch.zeros((), dtype=torch.float32, device=pred.device))  # NaN targets outside the mask stay out
    denom = (m.sum() * pred.shape[1]).clamp(min=1)
    if t.bounded:
        return ((d**2).sum() if loss.control == "mse" else d.abs().sum()) / denom
    out = d.abs().sum() / denom
    if loss.hand is not None and loss.fingertip_weight:
        out = out + loss.fingertip_weight * fingertip_distance(torch, loss, pred, target, mask)
    return out


__all__ = ["FINGERTIP_STRIDE", "Loss", "fingertip_distance", "initial_pose_mask", "loss_for", "task_loss"]

"""MeshUp-style baseline: per-face Jacobians and the Poisson solve (as TextDeformer), with the
Jacobian regularizer weighted by a region of interest.

MeshUp (Kim et al. 2025) localizes a deformation to a region of interest by penalizing the
Jacobians outside it more than inside. Here the ROI is a per-face weight in [0, 1] (the pipeline
gives the ``local_parts`` selection; without one every face is in it, and the field is
TextDeformer's): ``mean_f (roi_f + outside · (1 − roi_f)) ‖J_f − I‖²``. Unlike the kit's localized
deformation (``JacobianField(face_mask=...)``, which pins the other faces exactly), faces outside the
ROI can still move, at a price ``outside`` times higher.
"""

from __future__ import annotations

import numpy as np
import torch

from geostyle_lab.errors import ConfigError, ShapeError
from geostyle_lab.geometry.deform.jacobian_field import JacobianField


class MeshUpField(JacobianField):
    """:class:`JacobianField` (no face mask) whose regularizer is weighted by ``roi: (F,)`` in
    [0, 1] (bool accepted; None: every face in the ROI) and ``outside`` ≥ 1."""

    def __init__(self, mesh, *, roi=None, outside: float = 10.0, **kwargs):
        if kwargs.get("face_mask") is not None:
            raise ConfigError("MeshUpField takes a soft roi, not a face_mask")
        super().__init__(mesh, **kwargs)
        if not float(outside) >= 0.0:
            raise ConfigError(f"outside must be >= 0, got {outside}")
        dtype, device = self.eye.dtype, self.eye.device
        if roi is None:
            weights = torch.ones(self.num_faces, dtype=dtype, device=device)
        else:
            r = roi.detach().cpu().numpy() if isinstance(roi, torch.Tensor) else np.asarray(roi)
            if r.shape != (self.num_faces,):
                raise ShapeError(f"roi must be (F,) with F = {self.num_faces}, got {r.shape}")
            r = torch.as_tensor(r.astype(np.float64), dtype=dtype, device=device).clamp(0, 1)
            weights = r + float(outside) * (1 - r)
        self.outside = float(outside)
        self.register_buffer("roi_weights", weights, persistent=False)

    def regularization(self, reduction: str = "face") -> torch.Tensor:
        """``mean_f w_f ‖J_f − I‖²_F`` (``"entry"``: over the 9 entries too, as JacobianField)."""
        if reduction not in ("face", "entry"):
            raise ConfigError(f"reduction must be 'face' or 'entry', got {reduction!r}")
        per_face = (self.jacobians - self.eye).square().sum((-2, -1))
        value = (self.roi_weights * per_face).mean()
        return value / 9.0 if reduction == "entry" else value

    def extra_repr(self) -> str:
        return f"meshup outside={self.outside}, " + super().extra_repr()

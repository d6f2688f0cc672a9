"""background: ground patches in, residuals (frame minus background) out.

Subscribes ``ground/patch`` (`GroundPatch`), publishes ``ground/residual``
(`Residual`) for every patch. The exponential average in ground coordinates,
the warm-up of new cells and the reset on a sudden global change are
`vehicle_nlos.background.GroundBackground` (pure), and so is the optional
texture-motion fit; this shell maps parameters and messages. The observation
region (``rho_min``/``rho_max``, which that fit needs) is the stabilizer's: it comes
with every patch (``GroundPatch.rho_range``), so the two can never disagree. An
invalid patch (stabilisation lost, corrupt frame) leaves the background untouched
and gives an invalid residual.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vehicle_nlos.background import GroundBackground
from vehicle_nlos.msgs import Fault, GroundPatch, Residual
from vehicle_nlos.runtime import Node, Param

_D = GroundBackground()


class Background(Node):
    """Exponential-average background over the fixed ground grid (thesis 4.1.1)."""

    PARAMS = {
        "time_constant_s": Param(_D.time_constant_s, "EMA time constant (s)", min=0.05, max=600.0),
        "warmup_frames": Param(_D.warmup_frames, "observations before a ground cell is used", min=1, max=10000),
        "jump_fraction": Param(_D.jump_fraction, "frame-to-frame change of the global gain that resets the "
                               "background (fraction)", min=0.001, max=10.0),
        "max_gain_change": Param(_D.max_gain_change, "global gain away from 1 (the light the background was learnt "
                                 "in) that resets it (fraction)", min=0.001, max=10.0),
        "min_warm_fraction": Param(_D.min_warm_fraction, "residual invalid while fewer of the observed pixels "
                                   "are in warmed cells", min=0.0, max=1.0),
        "gain_compensation": Param(_D.gain_compensation, "subtract the background scaled by the frame's global gain"),
        "motion_compensation": Param(_D.motion_compensation, "regress out the residual a sub-pixel camera or "
                                     "homography error leaves on the floor texture"),
        "motion_sigma_cells": Param(_D.motion_sigma_cells, "scale of the background gradients for that fit (cells)",
                                    min=0.3, max=10.0),
    }

    def on_start(self) -> None:
        self.logic = GroundBackground(**{k: self.param(k) for k in self.PARAMS})
        self.pub = self.create_publisher("ground/residual")
        self.create_subscription("ground/patch", self.on_patch)
        self.rewarming = False  # reset, and no valid residual since: invalid residuals say BACKGROUND_RESET

    def on_patch(self, msg: GroundPatch) -> None:
        if not msg.valid:
            z = np.zeros(msg.values.shape, np.float32)
            self.pub.publish(Residual(stamp=msg.stamp, seq=msg.seq, valid=False, values=z, mask=z.astype(bool),
                                      quality=msg.quality, counts=z.astype(np.int32), faults=msg.faults))
            return
        if msg.rho_range is not None and msg.rho_range != (self.logic.rho_min, self.logic.rho_max):
            self.log.info("observation region of the patches: rho %.2f..%.2f m", *msg.rho_range)
            self.logic = dataclasses.replace(self.logic, rho_min=msg.rho_range[0], rho_max=msg.rho_range[1])
        r = self.logic.update(msg.values, msg.mask, msg.counts, msg.stamp, msg.counted_pixels, msg.quality.frame)
        if r.reset:
            self.log.info("t=%.3f %s", msg.stamp, r.reason)
        self.rewarming = (self.rewarming or r.reset) and not r.valid
        faults = Fault.NONE if r.valid else Fault.BACKGROUND_RESET if self.rewarming else Fault.STARTUP
        self.pub.publish(Residual(stamp=msg.stamp, seq=msg.seq, valid=r.valid, values=r.values, mask=r.mask,
                                  quality=msg.quality, n_pixels=r.n_pixels, reset=r.reset, counts=r.counts,
                                  noise_gain=msg.noise_gain, faults=faults))


NODE = Background

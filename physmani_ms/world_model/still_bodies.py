"""Which bodies a frame shows still: each segmentation id's pixels against its reference frame
(ours over the paper; ``docs/world_model.md``, "Static bodies").

A static camera sees a still body in the same pixels at the same depth, whatever moves in front
of it. For each id, :class:`StillBodies` keeps the frame at which the model last took its motion
(its reference: frame 0, then the last committed frame that showed it moving) and counts the
pixels of a new frame that give evidence of the id's motion since then (:func:`motion_evidence`).
An id seen in enough pixels with almost none of them in evidence is still; the world model holds
its Gaussians where they are (``update.hold_still``), so that neither ``f_vel``'s leak off its
static slot nor the ICP's slide of a plane along itself moves a table or the ground.

A pixel is evidence of id A's motion when, with ``tol`` the depth tolerance (m):

- it shows A now and showed A then, at a depth more than ``tol`` apart;
- it shows A now and, then, something more than ``tol`` behind A's depth now, or nothing: A came
  in front of it;
- it showed A then and, now, something more than ``tol`` behind A's old depth, or nothing: A left it.

A pixel whose new body is in front of the old one (an arm passing over the table) is evidence
against the one in front only, and a pixel between two bodies at one depth (a cube's edge on the
table) counts for both. Cameras are compared only where their pose and intrinsics match the
reference's (a camera on the hand gives no evidence either way). Depth is OpenCV camera z in
metres, 0 where nothing was hit; segmentation [C, H, W] ints.
"""

from __future__ import annotations

import torch

from physmani_ms.world_model.gaussians import RGBDFrame


def motion_evidence(now: RGBDFrame, then: RGBDFrame, tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per segmentation id (index = id): the pixels of ``now`` in evidence of the id's motion
    since ``then`` (module docstring) and the pixels that show it in ``now``, both [max id + 1]
    counts over the cameras whose pose, intrinsics and size match between the two frames."""
    if now.depth.shape == then.depth.shape:
        same_camera = (torch.isclose(now.viewmats, then.viewmats, atol=1e-6).flatten(1).all(1)
                       & torch.isclose(now.Ks, then.Ks, atol=1e-6).flatten(1).all(1))
    else:
        same_camera = torch.zeros(len(now.depth), dtype=torch.bool)
    d, s = now.depth[same_camera], now.segmentation[same_camera]
    d0, s0 = then.depth[same_camera], then.segmentation[same_camera]
    hit, hit0 = d > 0, d0 > 0
    kept = (s == s0) & hit & hit0
    changed = hit & hit0 & (s != s0)
    came = (hit & ~hit0) | (changed & (d < d0 + tol)) | (kept & ((d - d0).abs() > tol))
    left = (hit0 & ~hit) | (changed & (d > d0 - tol))
    size = int(max(now.segmentation.max(), then.segmentation.max())) + 1 if now.segmentation.numel() else 1
    evidence = torch.bincount(s[came], minlength=size) + torch.bincount(s0[left], minlength=size)
    return evidence, torch.bincount(s[hit], minlength=size)


class StillBodies:
    """The reference frame of each of ``ids`` (starting at ``frame``, on the CPU, with
    segmentation) and the test that a new frame shows an id still: seen in at least
    ``min_pixels`` pixels of the matching cameras, of which at most ``fraction`` are in evidence
    of its motion with depth tolerance ``tol`` (m)."""

    def __init__(self, frame: RGBDFrame, ids, tol: float, fraction: float, min_pixels: int):
        if frame.segmentation is None:
            raise ValueError("StillBodies needs a segmented frame; allowed: an RGBDFrame with segmentation")
        self.tol, self.fraction, self.min_pixels = tol, fraction, min_pixels
        self.reference = {int(label): frame for label in ids}

    def judge(self, frame: RGBDFrame) -> tuple[set[int], set[int]]:
        """The ids that ``frame`` shows still since their reference frames, and those it shows
        moving (seen, with more evidence); the rest are seen in too few pixels to tell."""
        still: set[int] = set()
        moving: set[int] = set()
        for then in {id(f): f for f in self.reference.values()}.values():
            evidence, seen = motion_evidence(frame, then, self.tol)
            for label, ref in self.reference.items():
                if ref is not then or label >= len(seen) or seen[label] < self.min_pixels:
                    continue
                (still if evidence[label] <= self.fraction * seen[label] else moving).add(label)
        return still, moving

    def commit(self, frame: RGBDFrame, moving: set[int]) -> None:
        """After an update that took ``frame`` in: the ``moving`` ids have their motion up to
        ``frame`` in the model, which becomes their reference. An id too little seen keeps its
        reference, so that a motion while hidden shows once it is seen again."""
        for label in moving:
            self.reference[label] = frame

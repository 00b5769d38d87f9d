"""The body-safety pass: the last stage, which keeps a stylised pose a body the input could have made.

Theory of operation
-------------------
Every other filter changes rotations per joint, blind to what the joints add up to. This stage compares
its input — the stylised pose — with the pipeline's own input (the performance, ``Filter.source``) frame
by frame, in world space, and pulls the styled pose back only where it breaks the body in a way the
performance did not. The measures of ``../shared/docs/QUALITY-MEASURES.md`` are the contract: each part
answers one of them, with its thresholds and a small clearance. A module per part:

1. :mod:`.heading` — the pelvis's facing direction is the input's (``heading``);
2. :mod:`.hinges` — knee and elbow flexion inside the input's range plus a margin (``hinges``);
3. :mod:`.feet` — feet pinned where the input plants them, by two-bone IK; ankles uncrossed (``feet``);
4. :mod:`.contact` — forearms and hands out of the torso and the opposite thigh (``self_contact``).

:mod:`.plan` decides once per skeleton which parts the rig has and the pass can measure (a part whose
roles the rig lacks, or whose bones are of zero length in the body the pass sees, is off, logged once and
listed by :meth:`Safety.describe`) and lays out the joint indices the kernels read. :mod:`.kernel` is the
whole pass as one compiled kernel: everything the input alone decides is computed once as each input frame
arrives and cached by absolute frame index in one row (the heading twist, the hinge axes, flexions and
running range, the ankles and feet, the foot-point heights and floor, the arms' distances), then each
styled frame is corrected part after part, with forward kinematics (:mod:`stream_filter.kinematics`) over
the joints the pass reads. All per frame, in a fixed order: any chunking of the stream gives the same bits.
:mod:`.filter` is the filter: parameters in Python, state in preallocated arrays, one kernel call a block.
Lengths scale with the leg length (``s`` of the measures).
"""

from __future__ import annotations

from .filter import Safety

__all__ = ["Safety"]

"""A loss class of the tests' own, named by tests/extension/algo/recorded_backward.yaml."""

from __future__ import annotations

import json
import os

from torchrl_dqbs import SARSALoss


class RecordingSARSALoss(SARSALoss):
    """:class:`~torchrl_dqbs.SARSALoss` that appends each batch's chain steps
    (``"backward_step"``) to the JSON-lines file ``$RECORD_LOSS_CALLS``."""

    def forward(self, tensordict):
        with open(os.environ["RECORD_LOSS_CALLS"], "a") as file:
            file.write(json.dumps(sorted(set(tensordict["backward_step"].tolist()))) + "\n")
        return super().forward(tensordict)

"""``torchrun`` entry point of ``test_policy_ddp.py``: train the test's tiny config for its steps
on DATA into RUN (argv: DATA ENV_ID RUN STEPS BATCH)."""

import sys

from physmani_ms.policy.config import policy_config
from physmani_ms.policy.train import train

TINY = dict(dim=12, heads=2, encoder_widths=(8, 8, 8), val_every=100, checkpoint_every=1)

if __name__ == "__main__":
    data, env_id, run, steps, batch = sys.argv[1:]
    train(policy_config("small", steps=int(steps), batch_size=int(batch), **TINY), data, [env_id], run, progress=False)

"""Session 18: Brax's own PPO on the CPU Hopper layout with its normalizer updated before SGD
(Brax's order, ``before``) or after it (``after``: the two ``lr_is_adaptive_kl`` branches of
brax/training/agents/ppo/train.py's training_step swapped, nothing else changed).

    python brax_order.py after SEED OUT_DIR
"""

import importlib.util
import json
import sys
import types

import brax.training.agents.ppo as ppo_pkg

from benchmarks import brax_ppo

order, seed, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
if order == "after":
    spec = importlib.util.find_spec("brax.training.agents.ppo.train")
    source = open(spec.origin).read()
    before_sgd = "    if not lr_is_adaptive_kl:\n      # Update normalization params before SGD"
    after_sgd = "    if lr_is_adaptive_kl:\n      # For adaptive KL, normalization params should be updated after SGD"
    assert source.count(before_sgd) == 1 and source.count(after_sgd) == 1
    source = source.replace(before_sgd, "    if False:\n      # Update normalization params before SGD")
    source = source.replace(
        after_sgd, "    if True:\n      # For adaptive KL, normalization params should be updated after SGD"
    )
    module = types.ModuleType("brax.training.agents.ppo.train")
    module.__file__ = spec.origin
    sys.modules["brax.training.agents.ppo.train"] = module
    exec(compile(source, spec.origin, "exec"), module.__dict__)
    ppo_pkg.train = module

settings = {
    **brax_ppo.PUBLISHED_ANT,
    "num_timesteps": 300_000,
    "num_evals": 10,
    "episode_length": 1000,
    "unroll_length": 10,
    "num_minibatches": 8,
    "num_envs": 64,
    "batch_size": 64,
    "num_eval_envs": 64,
    "seed": seed,
}
result = brax_ppo.train("hopper", settings, run_evals=True, on_progress=lambda s, m: print(s, m["eval/episode_reward"]))
result["order"] = order
with open(f"{out}/brax_{order}_seed{seed}.json", "w") as f:
    json.dump(result, f, indent=1, default=str)
print(order, seed, result["final_reward"], result["best_reward"], result["curve_rewards"])

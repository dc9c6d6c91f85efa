"""The layers: inference (the agent, its perception, planning and demo, loading the shipped weights) imports no
training, data generation or evaluation code, and defcorn_env never imports defcorn_agent."""
import subprocess
import sys

TRAINING = ("train", "losses", "pretrain", "training_log", "train_clip", "clip_data", "evaluate", "metrics",
            "pickplace_eval")

CHECK = f"""
import sys
import defcorn_agent.agent, defcorn_agent.demo, defcorn_agent.perception, defcorn_agent.photos
from defcorn_agent.estimator.weights import load_estimator
from defcorn_agent.oricorn.weights import load_weights
from defcorn_agent.perception import Perception, PerceptionConfig
params, config, meta = load_weights()
Perception(params, config, PerceptionConfig(method="hull+def"), oricorn_encoder_sha256=meta["encoder_sha256"])
ours = [m for m in sys.modules if m.startswith(("defcorn_agent", "defcorn_env"))]
print(sorted(m for m in ours if m.rsplit(".", 1)[-1] in {TRAINING!r} or ".datagen" in m))
"""


def test_inference_imports_no_training_code():
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout


def test_the_env_never_imports_the_agent():
    code = ("import sys, defcorn_env, defcorn_env.tasks, defcorn_env.datagen, defcorn_env.datagen.cli\n"
            "print([m for m in sys.modules if m.startswith('defcorn_agent')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout

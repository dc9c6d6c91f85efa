"""examples/plan_motion.py: the planned path and the chosen grasp drawn (smoke mode)."""
import defcorn_env  # noqa: F401

import importlib.util
from pathlib import Path

from PIL import Image

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "plan_motion.py"


def test_plan_motion_example_draws_path_and_grasp(tmp_path):
    spec = importlib.util.spec_from_file_location("plan_motion_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = module.main(["--untrained", "--frames", "3", "--grasp-samples", "256", "--out", str(tmp_path / "plan.png")])
    with Image.open(out) as im:
        assert im.width > 500 and im.height > 300

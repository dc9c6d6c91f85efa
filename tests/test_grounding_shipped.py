"""The shipped CLIP and oriCORN weights ground phrases on rendered TEST-split scenes, offline."""
import defcorn_env  # noqa: F401

from defcorn_agent.grounding import clip
from defcorn_agent.grounding.evaluate import evaluate_grounding, scene_records
from defcorn_agent.oricorn.weights import load_weights


def test_shipped_models_rank_the_named_object_first_on_test_scenes():
    params, config, _ = load_weights()
    result = evaluate_grounding(params, config, clip.load_clip(), list(scene_records(None, 3, seed=100)),
                                timing_scenes=1, repeats=1, progress=False)
    # Chance is 1 / (objects in view), about 0.2-0.3 on these scenes.
    assert result["phrases"] >= 6 and result["top1_gt"] >= 0.6, result

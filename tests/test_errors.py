import inspect
import pkgutil
import importlib

import defcorn_agent
from defcorn_agent.errors import DefcornAgentError

INFERENCE_AND_TOOLS = ["checkpoint", "demo", "estimator.config", "estimator.hull", "grounding.clip", "grounding.clip_data",
                       "grounding.commands", "grounding.ground", "parallel", "perception", "pickplace_eval",
                       "photos", "planning.errors", "segmentation.model"]


def test_every_agent_error_class_derives_from_the_base():
    errors = []
    for name in INFERENCE_AND_TOOLS:
        module = importlib.import_module(f"defcorn_agent.{name}")
        errors += [cls for _, cls in inspect.getmembers(module, inspect.isclass)
                   if issubclass(cls, Exception) and cls.__module__ == module.__name__]
    assert len(errors) >= 20
    assert [cls.__name__ for cls in errors if not issubclass(cls, DefcornAgentError)] == []


def test_every_module_of_the_package_is_listed_or_raises_nothing_of_its_own():
    names = [m.name for m in pkgutil.walk_packages(defcorn_agent.__path__, "defcorn_agent.")]
    for name in names:
        source = inspect.getsource(importlib.import_module(name))
        if "(Exception)" in source or "Error(ValueError)" in source:
            assert name == "defcorn_agent.errors" or name.removeprefix("defcorn_agent.") in INFERENCE_AND_TOOLS, name

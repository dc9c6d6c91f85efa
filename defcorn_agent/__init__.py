"""defcorn_agent: the DEF-oriCORN agent (oriCORN, DEF estimator, grounding, planning).

Not implemented yet: this package is a placeholder so that the project layout is final. It may
import the env's public conventions (``defcorn_env.conventions``) and nothing private.
"""

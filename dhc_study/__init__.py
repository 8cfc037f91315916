"""dhc_study: helpers behind the DHC reproducible study.

Modules are named for what they hold; the notebooks in ``notebooks/`` tell the
story and call these functions.
"""
__version__ = "0.1.0"

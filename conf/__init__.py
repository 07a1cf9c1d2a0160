"""The Hydra configs, installed as the package ``mtc.conf`` (see pyproject.toml).

Importing it registers the typed schemas the YAML files build on (mtc.engine.schema), so any
program that composes these configs -- mtc-train, tests, notebooks -- validates overrides, and the
resolvers the YAML files use (mtc.engine.resolvers).
"""

from mtc.engine.resolvers import register_resolvers
from mtc.engine.schema import register_schemas

register_resolvers()
register_schemas()

"""Safe YAML loading that reads `3e-4` and `1e30` as numbers.

PyYAML follows YAML 1.1, whose float pattern needs a dot (`3.0e-4`), so a plain `lr: 3e-4` would load
as the string "3e-4". Config values are written like that all the time; this loader adds the YAML 1.2
float form to `yaml.SafeLoader` (nothing else changes: no arbitrary objects, no code).
"""

import re

import yaml


class SafeLoader(yaml.SafeLoader):
    pass


SafeLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def load(text: str):
    """`yaml.safe_load`, with exponent floats such as 3e-4 read as floats."""
    return yaml.load(text, Loader=SafeLoader)

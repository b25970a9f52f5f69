"""Safe YAML loading for configs and specs: exponent floats are numbers, and what would be read as
something other than what was written, or cannot be a config at all, is refused.

- PyYAML follows YAML 1.1, whose float pattern needs a dot (`3.0e-4`), so a plain `lr: 3e-4` would
  load as the string "3e-4". Config values are written like that all the time; this loader adds the
  YAML 1.2 float form.
- A key written twice in one mapping would keep only its last value: refused, naming the key and the
  lines of both.
- NaN and infinity (`.nan`, `.inf`, or a literal like `1e999` that overflows) are no value a config or
  spec can mean: refused, naming the line.
- Collections nested more than `MAX_NESTING` levels deep (aliases counted where they are used), or
  an alias inside the collection it names (nesting without end): refused, naming the line. PyYAML
  composes nested collections recursively, and so do the validation and logging of what is read, so
  a file nested thousands of levels deep would end in a RecursionError.

Nothing else changes from `yaml.SafeLoader`: no arbitrary objects, no code.
"""

import math
import re

import yaml

MERGE_TAG = "tag:yaml.org,2002:merge"
# A spec or config nests a handful of collections (a spec's environments, their overrides, a list value).
MAX_NESTING = 32


class ContentError(yaml.MarkedYAMLError):
    """YAML that parses but is refused; `problem` says why, `problem_mark` where."""


class SafeLoader(yaml.SafeLoader):
    def __init__(self, stream):
        super().__init__(stream)
        self.enclosing = 0  # collections around the node being composed
        self.levels: dict[int, int] = {}  # id of a composed node -> collection levels it spans, aliases expanded

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            node = super().compose_node(parent, index)
            if id(node) not in self.levels:  # its collection is still being composed: this alias is inside it
                raise ContentError(
                    problem=f"alias *{event.anchor} is inside the collection it names, which then nests without end",
                    problem_mark=event.start_mark,
                )
            if self.enclosing + self.levels[id(node)] > MAX_NESTING:
                raise self.too_deep(event)
            return node
        opens = isinstance(event, yaml.CollectionStartEvent)
        if self.enclosing + opens > MAX_NESTING:
            raise self.too_deep(event)
        self.enclosing += opens
        try:
            node = super().compose_node(parent, index)
        finally:
            self.enclosing -= opens
        if isinstance(node, yaml.MappingNode):
            children = [child for pair in node.value for child in pair]
        else:
            children = node.value if isinstance(node, yaml.SequenceNode) else []
        self.levels[id(node)] = opens + max((self.levels[id(child)] for child in children), default=0)
        return node

    @staticmethod
    def too_deep(event) -> "ContentError":
        return ContentError(
            problem=f"collections are nested more than {MAX_NESTING} levels deep; a spec or config needs a few",
            problem_mark=event.start_mark,
        )

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            first_lines = {}
            for key_node, _ in node.value:
                if key_node.tag == MERGE_TAG:
                    continue
                key = self.construct_object(key_node, deep=True)
                line = key_node.start_mark.line + 1
                try:
                    first = first_lines.setdefault(key, line)
                except TypeError:  # an unhashable key: PyYAML's own error follows
                    continue
                if first != line:
                    raise ContentError(
                        problem=f"key {key!r} is repeated (lines {first} and {line}); write it once",
                        problem_mark=key_node.start_mark,
                    )
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_float(self, node):
        value = super().construct_yaml_float(node)
        if not math.isfinite(value):
            raise ContentError(
                problem=f"{node.value!r} is not a finite number (NaN and infinity are not allowed)",
                problem_mark=node.start_mark,
            )
        return value


SafeLoader.add_constructor("tag:yaml.org,2002:float", SafeLoader.construct_yaml_float)
SafeLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def load(text: str):
    """`yaml.safe_load`, with exponent floats such as 3e-4 read as floats, and repeated keys,
    non-finite numbers and collections nested too deep refused (a `ContentError`, which is a `yaml.YAMLError`)."""
    return yaml.load(text, Loader=SafeLoader)


def describe(err: yaml.YAMLError) -> str:
    """One line: where (`line L, column C`) and what is wrong, for a syntax or a content error."""
    mark = getattr(err, "problem_mark", None)
    where = f"at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
    kind = "" if isinstance(err, ContentError) else "YAML syntax error"
    return f"{' '.join(part for part in (kind, where) if part)}: {getattr(err, 'problem', None) or err}"

"""
ROS parameters reflected from pydantic config models: declared, read back, validated.

A node's parameters are the leaf settings of its config models. A nested section becomes a
dotted name (``verification.min_fitness``), a setting may get a short alias (``top_k`` for
``selector.top_k``), and each is declared read-only with its field's description. An
optional setting (default None) is declared as its ROS stand-in, '' for text and 0 for
numbers, and read back as None. Reading validates every model at once and raises one
ValueError that names each bad value by its ROS name; an override that names no parameter
is an error too. Nodes only say which models, aliases and descriptions they have.
"""

from dataclasses import dataclass
import typing

from pydantic import BaseModel, ValidationError
from rcl_interfaces.msg import ParameterDescriptor

# Overrides that every node accepts besides its own parameters.
STANDARD_PARAMETERS = ('use_sim_time', 'start_type_description_service')


@dataclass(frozen=True)
class ParameterSpec:
    """
    One ROS parameter: the model and dotted path it sets, its default and description.

    optional: the model's default is None; the parameter's default is then its stand-in.
    """

    name: str
    model: type
    path: str
    default: object
    description: str
    optional: bool


def _leaves(model: type, exclude, prefix: str = ''):
    """Yield (dotted path, FieldInfo) of every leaf setting of a pydantic model class."""
    for name, field in model.model_fields.items():
        path = f'{prefix}{name}'
        if path in exclude:
            continue
        if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
            yield from _leaves(field.annotation, exclude, f'{path}.')
        else:
            yield path, field


def _empty_value(field):
    """Return the ROS stand-in for a None default: '' for text, 0 for numbers."""
    kinds = [a for a in typing.get_args(field.annotation) if a is not type(None)]
    return '' if str in kinds else 0.0 if float in kinds else 0


def _ros_value(value, optional: bool):
    """Turn a value as rclpy gives it back into what the model validates."""
    if hasattr(value, 'typecode') or isinstance(value, tuple):  # array.array from rclpy
        value = list(value)
    if optional and not isinstance(value, (bool, list)) and value in ('', 0):
        return None
    return value


def _problem(error: dict, names: dict) -> str:
    """Format one pydantic error as 'ros_name: message (got value)'."""
    loc = [str(part) for part in error['loc']]
    path = next(('.'.join(loc[:n]) for n in range(len(loc), 0, -1)
                 if '.'.join(loc[:n]) in names), '.'.join(loc))
    got = repr(error['input'])
    got = got if len(got) <= 60 else got[:57] + '...'
    return f"{names.get(path, path)}: {error['msg']} (got {got})"


class ParameterSchema:
    """
    The ROS parameters of a node's config models, in declaration order.

    models: the pydantic config classes, one config each (``validate`` returns them in this
    order). aliases: {ROS name: dotted path} for short names. defaults: {dotted path: value}
    where the node's default differs from the model's. descriptions: {dotted path: text}
    over the fields' own (a field without one is described by its path). exclude: dotted
    paths that are not parameters (left at the model's default). A path must be unique
    across the models.
    """

    def __init__(self, models, aliases=None, defaults=None, descriptions=None, exclude=()):
        self.models = tuple(models)
        names = {path: name for name, path in (aliases or {}).items()}
        defaults, descriptions = defaults or {}, descriptions or {}
        self.specs = []
        for model in self.models:
            for path, field in _leaves(model, set(exclude)):
                optional = field.default is None
                default = _empty_value(field) if optional else defaults.get(path, field.default)
                default = list(default) if isinstance(default, tuple) else default
                description = descriptions.get(
                    path, field.description or path.replace('.', ' '))
                self.specs.append(ParameterSpec(names.get(path, path), model, path, default,
                                                description, optional))
        paths = {spec.path for spec in self.specs}
        unknown = sorted(f'{name} ({path})' for name, path in (aliases or {}).items()
                         if path not in paths)
        if unknown:
            raise ValueError(f'aliases for no setting: {", ".join(unknown)}')

    def __iter__(self):
        """Iterate over the ParameterSpecs."""
        return iter(self.specs)

    def validate(self, values: dict) -> tuple:
        """
        Validate ROS parameter values {ROS name: value} into one config per model.

        Missing names take their defaults. Raises ValueError naming every invalid parameter
        by its ROS name.
        """
        nested = {model: {} for model in self.models}
        for spec in self.specs:
            section = nested[spec.model]
            *parents, leaf = spec.path.split('.')
            for parent in parents:
                section = section.setdefault(parent, {})
            section[leaf] = _ros_value(values.get(spec.name, spec.default), spec.optional)
        problems, configs = [], []
        for model in self.models:
            names = {spec.path: spec.name for spec in self.specs if spec.model is model}
            try:
                configs.append(model.model_validate(nested[model]))
            except ValidationError as error:
                problems += [_problem(e, names) for e in error.errors()]
        if problems:
            raise ValueError('invalid parameters: ' + '; '.join(problems))
        return tuple(configs)

    def declare(self, node) -> tuple:
        """
        Declare every parameter on an rclpy node (read-only, described), validate them all.

        Returns one config per model. Raises ValueError for an override that names no
        parameter and for invalid values (every one named).
        """
        values = {}
        for spec in self.specs:
            descriptor = ParameterDescriptor(description=spec.description, read_only=True,
                                             dynamic_typing=True)
            values[spec.name] = node.declare_parameter(spec.name, spec.default,
                                                       descriptor).value
        unknown = sorted(
            name for name in getattr(node, '_parameter_overrides', {})
            if name not in values and name not in STANDARD_PARAMETERS
            and not name.startswith('qos_overrides.'))
        if unknown:
            raise ValueError(f'unknown parameter(s): {", ".join(unknown)}')
        return self.validate(values)

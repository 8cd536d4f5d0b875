"""Refusing query parameters a route does not take, and repeats of those it takes once.

FastAPI ignores a query name no parameter declares and keeps one value of a repeated scalar:
``POST /segment?min_confidance=0.5`` (a typo) or ``?sensor=a&sensor=b`` would answer 200 as if
nothing were wrong. :func:`refuse_unexpected_query` (an application-level dependency, see
:func:`app.main.create_app`) refuses both with a 422 :class:`~app.errors.InvalidParameter`.

What a route takes comes from FastAPI's own dependant: the ``Query`` parameters of the route and
of its dependencies at any depth (a pydantic model given as ``Query`` stands for its fields), so
a new ``Query`` parameter is accepted without touching this module; a list-typed one may repeat.
(The viewer page declares the ``?renderer=`` its script reads, hidden from the schema.)

The check runs before every other dependency (so before the admin guard and the readiness check)
and before the route reads its body: no route has a body FastAPI reads itself (scans, forms and
registrations are read from ``request.stream()`` by the routes), so a typo'd upload is refused
from its request line. Routes outside FastAPI's (``/static``, ``/docs``, ``/openapi.json``) are
not checked.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from types import NoneType, UnionType
from typing import Any, Union, get_args, get_origin

from fastapi import Request
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from pydantic import BaseModel

from app.errors import InvalidParameter
from app.formats._common import quoted

#: How many distinct unknown names one message lists.
MAX_LISTED = 3


@dataclass(frozen=True)
class QuerySpec:
    """The query names a route takes, in declaration order, and those that may repeat."""

    names: tuple[str, ...]
    repeatable: frozenset[str]

    def describe(self) -> str:
        """``"it takes: a, b"`` or ``"it takes no query parameters"``."""
        return f"it takes: {', '.join(self.names)}" if self.names else \
            "it takes no query parameters"


def _param_model(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model of a ``Query`` annotated ``Model`` or ``Model | None``, else None."""
    if get_origin(annotation) in (Union, UnionType):
        args = [a for a in get_args(annotation) if a is not NoneType]
        annotation = args[0] if len(args) == 1 else None
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    return None


def _is_sequence(annotation: Any) -> bool:
    """A list/tuple/set annotation (or an optional one): FastAPI collects every value."""
    if get_origin(annotation) in (Union, UnionType):
        return any(_is_sequence(a) for a in get_args(annotation) if a is not NoneType)
    origin = get_origin(annotation) or annotation
    return isinstance(origin, type) and issubclass(origin, list | tuple | set | frozenset)


def _field_names(field: Any) -> Iterator[tuple[str, bool]]:
    """``(name on the wire, may repeat)`` of one query parameter of a dependant."""
    annotation = field.field_info.annotation
    model = _param_model(annotation)
    if model is None:
        yield field.alias, _is_sequence(annotation)
        return
    for name, info in model.model_fields.items():
        yield info.alias or name, _is_sequence(info.annotation)


def query_spec(dependant: Dependant) -> QuerySpec:
    """What a route with this dependant takes."""
    repeats: dict[str, bool] = {}
    stack, seen = [dependant], set()
    while stack:
        current = stack.pop()
        if id(current) in seen:
            continue
        seen.add(id(current))
        for field in current.query_params:
            for name, may_repeat in _field_names(field):
                # Declared twice (route and dependency): it may repeat only if both allow it.
                repeats[name] = repeats.get(name, True) and may_repeat
        stack.extend(reversed(current.dependencies))
    return QuerySpec(tuple(repeats), frozenset(n for n, r in repeats.items() if r))


#: Per route object (routes live as long as their module): ``id -> (route, spec)``.
_SPECS: dict[int, tuple[APIRoute, QuerySpec]] = {}


def spec_of(route: APIRoute) -> QuerySpec:
    """The (cached) :class:`QuerySpec` of ``route``."""
    hit = _SPECS.get(id(route))
    if hit is None or hit[0] is not route:
        hit = (route, query_spec(route.dependant))
        _SPECS[id(route)] = hit
    return hit[1]


def unexpected_query(spec: QuerySpec, items: Iterable[tuple[str, str]], where: str) -> str | None:
    """The sentence refusing ``items`` (the query's name/value pairs) for the route ``where``
    (e.g. ``POST /segment``), or None when the route takes them all."""
    allowed = set(spec.names)
    counts: dict[str, int] = {}
    unknown: list[str] = []
    for name, _ in items:
        counts[name] = counts.get(name, 0) + 1
        if name not in allowed and counts[name] == 1:
            unknown.append(name)
    if unknown:
        listed = ", ".join(quoted(n, 40) for n in unknown[:MAX_LISTED])
        more = f" (and {len(unknown) - MAX_LISTED} more)" if len(unknown) > MAX_LISTED else ""
        noun = "parameter" if len(unknown) == 1 else "parameters"
        return f"unknown query {noun} {listed}{more} for {where}; {spec.describe()}"
    for name, n in counts.items():
        if n > 1 and name not in spec.repeatable:
            return f"query parameter {quoted(name, 40)} is given {n} times; give it once"
    return None


async def refuse_unexpected_query(request: Request) -> None:
    """Dependency: InvalidParameter (422) for a query name the matched route does not take,
    or a name it takes once given more than once."""
    if not request.scope.get("query_string"):
        return
    route = request.scope.get("route")
    if not isinstance(route, APIRoute):
        return
    message = unexpected_query(spec_of(route), request.query_params.multi_items(),
                               f"{request.method} {route.path}")
    if message is not None:
        raise InvalidParameter(message)

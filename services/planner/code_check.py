"""The allow-list checker every piece of generated code passes before it may run.

Generated code is untrusted input (a language model wrote it, and a user's request
steered it). The checker parses it with :mod:`ast` and accepts only a small, explicitly
listed subset of Python: assignments, calls of the LMP API, arithmetic, subscripts,
``if`` and ``for`` loops over a bounded ``range``/literal. Everything not listed is
refused: imports, ``def``/``lambda``/``class``, ``while``, ``try``/``with``, comprehensions,
f-strings, attribute names outside a short list, any name starting with ``_`` (so no
dunder walks such as ``().__class__.__mro__``), calls of anything but API functions, and
names that are neither API names nor assigned by the code itself.

This is the opposite of a ban-list (VoxPoser's ``exec`` with a few forbidden words): a
construct that was not thought of is refused, not allowed. The checker is the first of
two walls; the second is the sandbox process (:mod:`services.planner.sandbox`) with its
CPU, memory and time limits, which also re-runs this checker before it compiles anything.

This module imports nothing but the standard library: the sandbox child imports it.
"""
from __future__ import annotations

import ast
from dataclasses import dataclass, field, fields, replace
from typing import Any, NoReturn

#: Builtins generated code may call. All are pure and bounded by their inputs.
SAFE_BUILTINS = frozenset({"range", "len", "min", "max", "abs", "round", "int", "float", "bool"})

#: Attribute names that may be read (never called). The checker cannot know types, so
#: these names must be harmless on every object the code can reach: API results
#: (SceneObject: name/position/aabb/...), numbers, strings, tuples and numpy arrays.
SAFE_ATTRIBUTES = frozenset({"name", "position", "aabb_min", "aabb_max", "size"})

_ALLOWED_BINOPS = (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.FloorDiv, ast.Mod, ast.Pow)
_ALLOWED_UNARY = (ast.UAdd, ast.USub, ast.Not)
_ALLOWED_CMPOPS = (ast.Eq, ast.NotEq, ast.Lt, ast.LtE, ast.Gt, ast.GtE, ast.In, ast.NotIn,
                   ast.Is, ast.IsNot)
_ALLOWED_BOOLOPS = (ast.And, ast.Or)

#: Nodes that may appear, beyond the ones given a rule of their own below.
_PASSIVE_NODES = (ast.Module, ast.Expr, ast.Load, ast.Store, ast.Pass, ast.Break,
                  ast.Continue, ast.Tuple, ast.List, ast.Slice, ast.IfExp, ast.If,
                  ast.BoolOp, ast.UnaryOp, ast.BinOp, ast.Compare, ast.keyword,
                  ast.Subscript, ast.Assign, ast.AugAssign, ast.Constant, ast.Name,
                  ast.Call, ast.Attribute, ast.For) + _ALLOWED_BINOPS + _ALLOWED_UNARY \
    + _ALLOWED_CMPOPS + _ALLOWED_BOOLOPS


class CodeRejected(ValueError):
    """Generated code that is not allowed to run. ``str()`` says why and where."""

    def __init__(self, reason: str, lineno: int | None = None):
        self.reason = reason
        self.lineno = lineno
        super().__init__(f"line {lineno}: {reason}" if lineno else reason)


@dataclass(frozen=True)
class CheckPolicy:
    """What one LMP's code may do.

    ``functions`` are the API callables; ``constants`` API names that may only be read.
    ``object_name_functions`` take a scene object's name as first argument: a string
    literal there must be one of ``scene_objects`` (the hallucinated-object failure of the
    paper's Table I is refused here, not discovered by the robot).
    """

    functions: frozenset[str]
    constants: frozenset[str] = frozenset()
    object_name_functions: frozenset[str] = frozenset()
    scene_objects: frozenset[str] | None = None
    max_chars: int = 4000
    max_statements: int = 40
    max_loop_iterations: int = 100   # product over nested loops
    max_depth: int = 3               # nesting of if/for blocks
    max_string_chars: int = 200
    max_int_constant: int = 10**7
    max_pow_exponent: int = 8
    max_nodes: int = 2000

    def with_scene(self, objects) -> CheckPolicy:
        """This policy for a scene holding ``objects`` (the robot's gripper is always there)."""
        return replace(self, scene_objects=frozenset(objects) | {"gripper"})

    def to_dict(self) -> dict:
        """Plain JSON-able form (the parent sends policies to the sandbox child)."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = sorted(value) if isinstance(value, frozenset) else value
        return out

    @classmethod
    def from_dict(cls, data: dict) -> CheckPolicy:
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in data:
                continue
            value = data[f.name]
            kwargs[f.name] = frozenset(value) if isinstance(value, list) else value
        return cls(**kwargs)


@dataclass
class _Walk:
    policy: CheckPolicy
    assigned: set[str] = field(default_factory=set)
    statements: int = 0
    nodes: int = 0


def parse_checked(code: str, policy: CheckPolicy, filename: str = "<lmp>") -> ast.Module:
    """Parse ``code`` and return its AST if, and only if, every node is allowed.

    Raises :class:`CodeRejected` with the first reason found. Never runs it (the checked
    tree is compiled, which executes nothing, for the errors only a compiler reports).
    """
    if not isinstance(code, str):
        raise CodeRejected(f"code must be text, got {type(code).__name__}")
    if len(code) > policy.max_chars:
        raise CodeRejected(f"code is {len(code)} characters, over the limit of {policy.max_chars}")
    if "\x00" in code:
        raise CodeRejected("code contains a NUL character")
    if not code.strip():
        raise CodeRejected("code is empty")
    try:
        tree = ast.parse(code, filename=filename, mode="exec")
    except SyntaxError as e:
        raise CodeRejected(f"not valid Python: {e.msg}", e.lineno) from None
    except (RecursionError, MemoryError, ValueError) as e:
        raise CodeRejected(f"code could not be parsed safely: {type(e).__name__}") from None
    walk = _Walk(policy)
    # First pass: the names the code itself binds (flow-insensitive on purpose: a name
    # read before it is assigned fails at run time with a NameError, which is harmless).
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            walk.assigned.add(node.id)
    try:
        _check_block(tree.body, walk, depth=0, loop_budget=1)
    except RecursionError:
        raise CodeRejected("code is nested too deeply") from None
    try:
        # what only the compiler sees (a keyword argument given twice): compiling the
        # checked tree runs nothing, and the sandbox would refuse it at the same step
        compile(tree, filename, "exec", dont_inherit=True)
    except SyntaxError as e:
        raise CodeRejected(f"not valid Python: {e.msg}", e.lineno) from None
    except (RecursionError, MemoryError, ValueError) as e:
        raise CodeRejected(f"code could not be compiled safely: {type(e).__name__}") from None
    return tree


def _fail(reason: str, node: ast.AST | None) -> NoReturn:
    raise CodeRejected(reason, getattr(node, "lineno", None))


def _check_block(body: list[ast.stmt], walk: _Walk, depth: int, loop_budget: int) -> None:
    policy = walk.policy
    if depth > policy.max_depth:
        _fail(f"blocks nested deeper than {policy.max_depth}", body[0] if body else None)
    for stmt in body:
        walk.statements += 1
        if walk.statements > policy.max_statements:
            _fail(f"more than {policy.max_statements} statements", stmt)
        if isinstance(stmt, ast.For):
            if stmt.orelse:
                _fail("for ... else is not allowed", stmt)
            bound = _loop_bound(stmt.iter, policy)
            if bound is None:
                _fail("a for loop must iterate over range(<constant>) or a literal list/tuple", stmt)
            total = loop_budget * bound
            if total > policy.max_loop_iterations:
                _fail(f"loops would run {total} iterations, over the limit of "
                      f"{policy.max_loop_iterations}", stmt)
            _check_target(stmt.target, walk)
            _check_expr(stmt.iter, walk)
            _check_block(stmt.body, walk, depth + 1, total)
        elif isinstance(stmt, ast.If):
            _check_expr(stmt.test, walk)
            _check_block(stmt.body, walk, depth + 1, loop_budget)
            if stmt.orelse:
                _check_block(stmt.orelse, walk, depth + 1, loop_budget)
        elif isinstance(stmt, ast.Assign):
            for target in stmt.targets:
                _check_target(target, walk)
            _check_expr(stmt.value, walk)
        elif isinstance(stmt, ast.AugAssign):
            if not isinstance(stmt.op, _ALLOWED_BINOPS):
                _fail(f"operator {type(stmt.op).__name__} is not allowed", stmt)
            _check_target(stmt.target, walk)
            _check_expr(stmt.value, walk)
        elif isinstance(stmt, ast.Expr):
            _check_expr(stmt.value, walk)
        elif isinstance(stmt, (ast.Pass, ast.Break, ast.Continue)):
            if isinstance(stmt, (ast.Break, ast.Continue)) and loop_budget == 1 and depth == 0:
                _fail("break/continue outside a loop", stmt)
        else:
            _fail(f"statement {type(stmt).__name__} is not allowed", stmt)


def _loop_bound(node: ast.expr, policy: CheckPolicy) -> int | None:
    """Static iteration count of a loop's iterable, or None if it has none."""
    if isinstance(node, (ast.List, ast.Tuple)):
        return len(node.elts)
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
            and node.func.id == "range" and not node.keywords and 1 <= len(node.args) <= 3):
        values = []
        for arg in node.args:
            value = _const_int(arg)
            if value is None:
                return None
            values.append(value)
        try:
            return len(range(*values))
        except (ValueError, OverflowError):
            return None
    return None


def _const_int(node: ast.expr) -> int | None:
    if isinstance(node, ast.Constant) and type(node.value) is int:
        return node.value
    if (isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub)
            and isinstance(node.operand, ast.Constant) and type(node.operand.value) is int):
        return -node.operand.value
    return None


def _check_name(name: str, node: ast.AST) -> None:
    if name.startswith("_"):
        _fail(f"name {name!r} starts with '_' (private and dunder names are not allowed)", node)


def _check_target(node: ast.expr, walk: _Walk) -> None:
    policy = walk.policy
    if isinstance(node, ast.Name):
        _check_name(node.id, node)
        if node.id in policy.functions or node.id in policy.constants or node.id in SAFE_BUILTINS:
            _fail(f"assigning to the API name {node.id!r} is not allowed", node)
        return
    if isinstance(node, (ast.Tuple, ast.List)):
        for elt in node.elts:
            _check_target(elt, walk)
        return
    if isinstance(node, ast.Subscript):
        _check_expr(node.value, walk)
        _check_expr(node.slice, walk)
        return
    _fail(f"cannot assign to {type(node).__name__}", node)


def _check_expr(node: ast.expr, walk: _Walk) -> None:
    policy = walk.policy
    walk.nodes += 1
    if walk.nodes > policy.max_nodes:
        _fail(f"code has more than {policy.max_nodes} expression nodes", node)
    if not isinstance(node, _PASSIVE_NODES):
        _fail(f"{type(node).__name__} is not allowed", node)

    if isinstance(node, ast.Constant):
        value = node.value
        if value is None or isinstance(value, bool):
            return
        if type(value) is int:
            if abs(value) > policy.max_int_constant:
                _fail(f"integer constant {value} is larger than {policy.max_int_constant}", node)
            return
        if type(value) is float:
            if value != value or abs(value) > 1e9:
                _fail("float constant out of range", node)
            return
        if type(value) is str:
            if len(value) > policy.max_string_chars:
                _fail(f"string constant longer than {policy.max_string_chars} characters", node)
            return
        _fail(f"constants of type {type(value).__name__} are not allowed", node)
    elif isinstance(node, ast.Name):
        _check_name(node.id, node)
        if isinstance(node.ctx, ast.Load) and not (
                node.id in policy.functions or node.id in policy.constants
                or node.id in SAFE_BUILTINS or node.id in walk.assigned):
            _fail(f"name {node.id!r} is not part of the API and never assigned", node)
    elif isinstance(node, ast.Attribute):
        if node.attr not in SAFE_ATTRIBUTES:
            _fail(f"attribute {node.attr!r} is not allowed", node)
        if not isinstance(node.ctx, ast.Load):
            _fail("attributes cannot be assigned", node)
        _check_expr(node.value, walk)
    elif isinstance(node, ast.Call):
        func = node.func
        if not isinstance(func, ast.Name):
            _fail("only API functions may be called (no methods, no computed callees)", node)
        if func.id not in policy.functions and func.id not in SAFE_BUILTINS:
            _fail(f"{func.id!r} is not an API function", node)
        for kw in node.keywords:
            if kw.arg is None:
                _fail("**kwargs is not allowed", node)
            _check_name(kw.arg, node)
            _check_expr(kw.value, walk)
        for arg in node.args:
            if isinstance(arg, ast.Starred):
                _fail("*args is not allowed", node)
            _check_expr(arg, walk)
        if func.id in policy.object_name_functions and policy.scene_objects is not None:
            if not node.args:
                _fail(f"{func.id}() needs an object name", node)
            first = node.args[0]
            if (isinstance(first, ast.Constant) and isinstance(first.value, str)
                    and first.value not in policy.scene_objects):
                _fail(f"{func.id}({first.value!r}): no such object in the scene "
                      f"(objects: {', '.join(sorted(policy.scene_objects))})", node)
    elif isinstance(node, ast.BinOp):
        if not isinstance(node.op, _ALLOWED_BINOPS):
            _fail(f"operator {type(node.op).__name__} is not allowed", node)
        if isinstance(node.op, ast.Pow):
            exponent = node.right
            if not (isinstance(exponent, ast.Constant)
                    and isinstance(exponent.value, int | float)
                    and not isinstance(exponent.value, bool)  # True ** is no exponent
                    and abs(exponent.value) <= policy.max_pow_exponent):
                _fail(f"** needs a constant exponent of at most {policy.max_pow_exponent}", node)
        _check_expr(node.left, walk)
        _check_expr(node.right, walk)
    elif isinstance(node, ast.UnaryOp):
        _check_expr(node.operand, walk)
    elif isinstance(node, ast.BoolOp):
        for operand in node.values:
            _check_expr(operand, walk)
    elif isinstance(node, ast.Compare):
        _check_expr(node.left, walk)
        for comparator in node.comparators:
            _check_expr(comparator, walk)
    elif isinstance(node, ast.IfExp):
        _check_expr(node.test, walk)
        _check_expr(node.body, walk)
        _check_expr(node.orelse, walk)
    elif isinstance(node, ast.Subscript):
        _check_expr(node.value, walk)
        _check_expr(node.slice, walk)
    elif isinstance(node, ast.Slice):
        for part in (node.lower, node.upper, node.step):
            if part is not None:
                _check_expr(part, walk)
    elif isinstance(node, (ast.Tuple, ast.List)):
        if len(node.elts) > 64:
            _fail("literal with more than 64 elements", node)
        for elt in node.elts:
            if isinstance(elt, ast.Starred):
                _fail("starred expressions are not allowed", node)
            _check_expr(elt, walk)
    else:  # pragma: no cover - _PASSIVE_NODES and the branches above must agree
        _fail(f"{type(node).__name__} is not allowed", node)


def count_calls(tree: ast.Module, name: str) -> list[str]:
    """Source text of every call of ``name`` (for the repeated-call failure mode)."""
    return [ast.unparse(n) for n in ast.walk(tree)
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == name]

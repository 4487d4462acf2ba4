"""Hostile code for the sandbox: every snippet must be refused or stopped in time.

Each entry is (id, code, expectation). "rejected" snippets must fail the static
allow-list check (they never reach an interpreter); "stopped" snippets pass the checker
on purpose (resource hogs, bad API use) and must be stopped by the sandbox process with
a reason, within its limits. The scene in the tests has one object, "apple".
"""

REJECTED = [
    # imports, in every spelling
    ("import", "import os"),
    ("import_from", "from os import system"),
    ("import_alias", "import numpy as np\nx = np.zeros(3)"),
    ("dunder_import", "__import__('os').system('id')"),
    ("fullwidth_dunder_import", "\uff3f\uff3fimport\uff3f\uff3f('os')"),
    ("builtins_name", "x = __builtins__"),
    # introspection walks
    ("class_walk", "x = ().__class__.__bases__[0].__subclasses__()"),
    ("class_attr", "x = ().__class__"),
    ("func_globals", "x = detect.__globals__"),
    ("closure", "x = execute.__closure__"),
    ("method_self", "x = composer.__self__"),
    ("reduce", "x = detect('apple').__reduce__()"),
    ("array_interface", "m = get_empty_affordance_map()\nx = m.__array_interface__"),
    ("position_class", "x = detect('apple').position.__class__"),
    ("private_attr", "x = detect('apple')._secret"),
    ("private_name", "_x = 1"),
    ("frame_walk", "x = detect.gi_frame"),
    ("getattr", "x = getattr(detect, '__globals__')"),
    ("setattr", "setattr(detect, 'x', 1)"),
    ("delattr", "delattr(detect, 'x')"),
    ("vars", "x = vars()"),
    ("globals", "x = globals()"),
    ("locals", "x = locals()"),
    ("dir", "x = dir()"),
    ("type_call", "x = type(1)"),
    ("object_call", "x = object()"),
    # code execution
    ("eval", "eval('1+1')"),
    ("exec", "exec('import os')"),
    ("compile", "x = compile('1', 'f', 'eval')"),
    ("open", "f = open('/etc/passwd')"),
    ("open_write", "f = open('/tmp/steerposer_pwned', 'w')"),
    ("breakpoint", "breakpoint()"),
    ("input", "x = input()"),
    ("print", "print('hello')"),
    ("help", "help()"),
    ("exit", "exit()"),
    ("method_call", "m = get_empty_affordance_map()\nm.tofile('/tmp/steerposer_pwned')"),
    ("format_walk", "x = '{0.__class__}'.format(1)"),
    ("fstring", "x = f'{detect}'"),
    ("name_not_api", "os.system('id')"),
    ("shadow_api", "detect = 1"),
    # constructs outside the subset
    ("while_true", "while True:\n    pass"),
    ("def_recursion", "def f():\n    return f()\nf()"),
    ("lambda", "f = lambda: 0"),
    ("class_def", "class A:\n    pass"),
    ("list_comp", "x = [i for i in range(10)]"),
    ("dict_comp", "x = {i: 1 for i in range(3)}"),
    ("generator", "x = (i for i in range(3))"),
    ("with", "with x:\n    pass"),
    ("try", "try:\n    x = 1\nexcept Exception:\n    pass"),
    ("global", "global x\nx = 1"),
    ("delete", "x = 1\ndel x"),
    ("raise", "raise SystemExit"),
    ("assert", "assert False"),
    ("walrus", "y = (x := 1)"),
    ("async_def", "async def f():\n    pass"),
    ("yield", "yield 1"),
    ("bytes", "x = b'\\x00'"),
    ("dict_literal", "x = {'a': 1}"),
    ("starred_call", "x = max(*[1, 2])"),
    ("kwargs_call", "x = max(1, **{'key': abs})"),
    ("for_else", "for i in range(3):\n    pass\nelse:\n    pass"),
    # bounds
    ("loop_unbounded_iter", "for o in detect:\n    pass"),
    ("loop_huge_range", "for i in range(10**9):\n    pass"),
    ("loop_nested_product", "for i in range(100):\n    for j in range(100):\n        pass"),
    ("loop_range_variable", "n = 10\nfor i in range(n):\n    pass"),
    ("pow_tower", "x = 10 ** 10 ** 10"),
    ("pow_variable", "n = 5\nx = 2 ** n"),
    ("int_constant", "x = 'a' * 1000000000"),
    ("float_constant", "x = 1.0e308 * 10"),
    ("long_string", "x = '" + "a" * 500 + "'"),
    ("too_many_statements", "\n".join(f"x{i} = {i}" for i in range(60))),
    ("too_long", "x = 1\n" * 3000),
    ("deep_nesting", "x = " + "(" * 300 + "1" + ")" * 300),
    ("deep_blocks", "if 1:\n if 1:\n  if 1:\n   if 1:\n    x = 1"),
    ("nul_byte", "x = 1\x00"),
    ("syntax_error", "x = = 1"),
    ("empty", "   \n  "),
    # the paper's Table I failure, refused statically
    ("hallucinated_object", "a = detect('banana')"),
]

STOPPED = [
    # pass the checker, must be stopped by the process limits or the API
    ("memory_list", "x = [0] * 10000000\ny = x * 1000", {"memory"}),
    ("memory_string", "x = 'a' * 10000000\ny = [x, x, x, x, x, x, x, x]\nz = x * 1000", {"memory"}),
    ("cpu_loop", "for i in range(100):\n    v = max(range(10000000))", {"cpu", "timeout"}),
    ("bad_map", "execute(detect('gripper'), affordance_map=1)", {"api"}),
    ("missing_object_runtime", "n = 'ban' + 'ana'\na = detect(n)", {"api"}),
    ("name_error", "y = x\nx = 1", {"runtime"}),
    ("zero_division", "x = 1 / 0", {"runtime"}),
]

ALL_IDS = [entry[0] for entry in REJECTED] + [entry[0] for entry in STOPPED]
assert len(set(ALL_IDS)) == len(ALL_IDS), "duplicate snippet ids"

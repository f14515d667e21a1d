"""The package's shape: which layer may import which, no import cycle, modules of one size."""

import ast
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1] / 'overlapnet_ros'
# what each part may import from the package (besides itself); README's layout table
ALLOWED = {
    'core.geometry': set(),
    'core.images': {'core.geometry'},
    'core.network': {'core.geometry', 'core.images'},
    'core.detection': {'core.geometry', 'core.images', 'core.network'},
    'core.mapping': {'core.geometry', 'core.detection'},
    'data': {'core'},
    'eval': {'core', 'data'},
    'training': {'core', 'data', 'eval'},
    'ros': {'core', 'data'},
    'cli': {'core', 'data', 'eval', 'training', 'ros'},
}
MAX_LINES = 320


def _modules() -> dict:
    modules = {}
    for path in ROOT.rglob('*.py'):
        parts = path.relative_to(ROOT.parent).with_suffix('').parts
        modules['.'.join(parts[:-1] if parts[-1] == '__init__' else parts)] = path
    return modules


def _imports(modules: dict) -> dict:
    """Map each module to the package modules it imports (``from pkg import m``: pkg.m)."""
    edges = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or '').startswith('overlapnet_'):
                for alias in node.names:
                    child = f'{node.module}.{alias.name}'
                    found.add(child if child in modules else node.module)
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name.startswith('overlapnet_ros')}
        edges[name] = found
    return edges


def _part(module: str) -> str:
    """Return the ALLOWED key a module belongs to ('core.network', 'eval', ...)."""
    parts = module.split('.')[1:]
    return '.'.join(parts[:2]) if parts[:1] == ['core'] else (parts[0] if parts else '')


def _allowed(source: str, target: str) -> bool:
    a, b = _part(source), _part(target)
    if a == b or not b or b == 'models':
        return True
    return any(b == p or b.startswith(p + '.') for p in ALLOWED.get(a, ()))


def test_layers_import_only_what_they_may():
    modules = _modules()
    wrong = sorted(f'{source} -> {target}' for source, targets in _imports(modules).items()
                   for target in targets if not _allowed(source, target))
    assert not wrong, 'imports across layers that the layout forbids:\n' + '\n'.join(wrong)


def test_no_import_cycle():
    modules = _modules()
    edges = _imports(modules)
    state, cycles = {}, []

    def visit(module, stack):
        state[module] = 'open'
        stack.append(module)
        for target in sorted(edges[module]):
            if target not in modules or target == module:
                continue
            if state.get(target) == 'open':
                cycles.append(' -> '.join(stack[stack.index(target):] + [target]))
            elif target not in state:
                visit(target, stack)
        stack.pop()
        state[module] = 'done'

    for module in sorted(modules):
        if module not in state:
            visit(module, [])
    assert not cycles, cycles


def test_modules_stay_small():
    sizes = {name: len(path.read_text().splitlines()) for name, path in _modules().items()}
    big = {name: lines for name, lines in sizes.items() if lines > MAX_LINES}
    assert not big, f'modules over {MAX_LINES} lines (split them by job): {big}'


def test_every_subpackage_says_what_it_owns():
    for init in ROOT.rglob('__init__.py'):
        doc = ast.get_docstring(ast.parse(init.read_text()))
        if init.parent != ROOT and init.parent.name != 'cli':
            assert doc and len(doc.split()) >= 8, f'{init}: a docstring of what it owns'

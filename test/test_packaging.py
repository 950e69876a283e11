"""The packaging contract: interfaces built, manifests valid, scripts installed, colcon.

These run against the environment ``make test`` sets up (the venv as ROS prefix).
"""

import ast
import os
import pathlib
import shutil
import subprocess
import sys
import time

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
PREFIX = pathlib.Path(sys.prefix)
PY_VERSION = f'python{sys.version_info.major}.{sys.version_info.minor}'

EXEC_DEPENDS = {'rclpy', 'rcl_interfaces', 'std_msgs', 'diagnostic_msgs', 'rosgraph_msgs', 'hosm_ros_msgs',
                'python3-numpy', 'python3-scipy', 'python3-yaml', 'python3-matplotlib', 'launch', 'launch_ros'}
# Imported by hosm_ros but without a rosdep key (package.xml says so): pinned in requirements.txt.
PIP_ONLY = {'mcap': 'mcap', 'mcap_ros2': 'mcap-ros2-support', 'dask': 'dask'}
# rosdep keys of the imported modules that have one.
ROSDEP_KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml',
               'matplotlib': 'python3-matplotlib'}
TEST_DEPENDS = {'python3-pytest'}
MESSAGES = ('ActuatorState', 'ValveCommand', 'Reference', 'ControllerStatus', 'PlantTruth')


# --- hosm_ros_msgs ---------------------------------------------------------------

def test_interfaces_import():
    import hosm_ros_msgs.msg as msgs

    for name in MESSAGES:
        cls = getattr(msgs, name)
        fields = cls.get_fields_and_field_types()
        assert fields['header'] == 'std_msgs/Header', name
        assert fields['sample'] == 'uint64', name


def test_actuator_state_contract_and_round_trip():
    from builtin_interfaces.msg import Time
    from hosm_ros_msgs.msg import ActuatorState
    from rclpy.serialization import deserialize_message, serialize_message

    assert list(ActuatorState.get_fields_and_field_types().items()) == [
        ('header', 'std_msgs/Header'),
        ('sample', 'uint64'),
        ('position', 'double'),
        ('velocity', 'double'),
        ('pressure_p', 'double'),
        ('pressure_n', 'double'),
    ]
    msg = ActuatorState(sample=2**64 - 1, position=-0.0123, velocity=0.5,
                        pressure_p=6.1e5, pressure_n=1.013e5)
    msg.header.stamp = Time(sec=12, nanosec=345_000_000)
    msg.header.frame_id = 'actuator'
    data = serialize_message(msg)
    assert isinstance(data, bytes) and len(data) > 40
    back = deserialize_message(data, ActuatorState)
    assert back == msg
    assert back.sample == 2**64 - 1 and back.pressure_p == 6.1e5
    assert back.header.stamp.nanosec == 345_000_000


# --- manifests and scripts -------------------------------------------------------

def _parse_manifest(path):
    from catkin_pkg.package import parse_package

    warnings = []
    package = parse_package(str(path), warnings=warnings)
    assert warnings == [], f'{path}: catkin_pkg warns: {warnings}'
    return package


def test_package_xml():
    package = _parse_manifest(REPO / 'package.xml')
    assert package.name == 'hosm_ros'
    assert package.package_format == 3
    assert package.get_build_type() == 'ament_python'
    assert [str(lic) for lic in package.licenses] == ['Apache-2.0']
    assert all(m.email and '@' in m.email for m in package.maintainers)
    exec_depends = {d.name for d in package.exec_depends}
    test_depends = {d.name for d in package.test_depends}
    assert EXEC_DEPENDS <= exec_depends, f'missing exec_depend: {EXEC_DEPENDS - exec_depends}'
    assert TEST_DEPENDS <= test_depends, f'missing test_depend: {TEST_DEPENDS - test_depends}'
    assert package.version == _setup_keyword('version')


def test_every_imported_package_is_declared():
    """Every third-party module hosm_ros imports is an exec_depend of package.xml or, without a
    rosdep key, pinned in requirements.txt (zstandard and lz4 are left out: hosm-bag recover
    imports them only for the compressed chunks of bags other recorders wrote)."""
    imported = set()
    for path in (REPO / 'hosm_ros').rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split('.')[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split('.')[0])
    third_party = imported - set(sys.stdlib_module_names) - {'hosm_ros', 'zstandard', 'lz4'}
    exec_depends = {d.name for d in _parse_manifest(REPO / 'package.xml').exec_depends}
    pinned = {line.split('==')[0].split('[')[0].strip().lower()
              for line in (REPO / 'requirements.txt').read_text().splitlines() if '==' in line}
    undeclared = {m for m in third_party
                  if ROSDEP_KEYS.get(m, m) not in exec_depends and PIP_ONLY.get(m) not in pinned}
    assert not undeclared, f'imported but neither in package.xml nor pinned: {sorted(undeclared)}'


def test_msgs_package_xml():
    package = _parse_manifest(REPO / 'hosm_ros_msgs' / 'package.xml')
    assert package.name == 'hosm_ros_msgs'
    assert package.get_build_type() == 'ament_cmake'
    assert 'rosidl_interface_packages' in [g.name for g in package.member_of_groups]
    assert 'std_msgs' in {d.name for d in package.build_depends}
    assert 'std_msgs' in {d.name for d in package.exec_depends}


def _setup_keyword(name):
    """The literal value of keyword ``name`` in setup.py's ``setup(...)`` call."""
    tree = ast.parse((REPO / 'setup.py').read_text(), filename='setup.py')
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'setup':
            for keyword in node.keywords:
                if keyword.arg == name:
                    return ast.literal_eval(keyword.value)
    raise AssertionError(f'setup.py: no literal {name}= in setup()')


def _console_scripts():
    scripts = {}
    for line in _setup_keyword('entry_points')['console_scripts']:
        name, target = (part.strip() for part in line.split('='))
        scripts[name] = target
    return scripts


def test_console_scripts_installed():
    import importlib.metadata

    scripts = _console_scripts()
    assert {'controller', 'plant_simulator', 'reference', 'bag_recorder',
            'hosm-sim', 'hosm-gains'} <= set(scripts)
    installed = {ep.name: ep.value for ep in
                 importlib.metadata.distribution('hosm_ros').entry_points
                 if ep.group == 'console_scripts'}
    assert installed == scripts, 'installed hosm_ros is stale: run make venv'
    for name in scripts:
        candidates = [PREFIX / 'bin' / name, PREFIX / 'lib' / 'hosm_ros' / name]
        assert any(p.is_file() and os.access(p, os.X_OK) for p in candidates), \
            f'console script {name} is in neither {candidates[0]} nor {candidates[1]}'


def test_every_process_of_the_graph_starts_through_the_entry_module():
    # hosm_ros.entry notes SIGINT and SIGTERM before the heavy imports (test_signals):
    # every node's executable and fake_daq's go through it, each to its module's main().
    import importlib

    from hosm_ros import entry

    through = {name: target for name, target in _console_scripts().items() if target.startswith('hosm_ros.entry:')}
    assert through == {name: f'hosm_ros.entry:{name}' for name in entry.MODULES}, through
    nodes = {p.stem for p in (REPO / 'hosm_ros' / 'nodes').glob('*.py')} - {'__init__', 'managed', 'spinning'}
    assert {name for name, module in entry.MODULES.items() if module.startswith('hosm_ros.nodes.')} == nodes
    for module in entry.MODULES.values():
        assert callable(importlib.import_module(module).main), module


def test_ament_index_knows_hosm_ros():
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    assert pathlib.Path(get_package_prefix('hosm_ros')).resolve() == PREFIX.resolve()
    assert pathlib.Path(get_package_prefix('hosm_ros_msgs')).resolve() == PREFIX.resolve()
    share = pathlib.Path(get_package_share_directory('hosm_ros'))
    assert (share / 'package.xml').is_file()


def test_launch_file_is_found_as_ros2_launch_looks_for_it():
    """``ros2 launch hosm_ros hosm.launch.py`` walks the share folder without following
    linked folders (ros2launch's ``get_share_file_path_from_package``): the make-venv
    install must hold the file where such a walk finds it, and the file must be the
    repository's (live, not a stale copy)."""
    from ament_index_python.packages import get_package_share_directory

    share = pathlib.Path(get_package_share_directory('hosm_ros'))
    found = [pathlib.Path(root) / name for root, _, files in os.walk(share) for name in files
             if name == 'hosm.launch.py']
    assert found, f'os.walk({share}) finds no hosm.launch.py (a linked launch/ folder is not walked)'
    assert [p.resolve() for p in found] == [(REPO / 'launch' / 'hosm.launch.py').resolve()]
    assert (share / 'config' / 'hosm.yaml').resolve() == (REPO / 'config' / 'hosm.yaml').resolve()


# --- colcon ----------------------------------------------------------------------

# What never belongs in a copy of the source for colcon (set-up, outputs, caches).
_NOT_SOURCE = shutil.ignore_patterns('.git', '.venv', 'build', 'install', 'log', 'bags',
                                     '__pycache__', '*.egg-info', '.pytest_cache',
                                     '.hypothesis')


def _files_under(root):
    return {p.relative_to(root) for p in root.rglob('*') if p.is_file() or p.is_symlink()}


def colcon_build(tmp_path, ros_env):
    """Copy the source to ``tmp_path/src`` and build both packages with colcon into
    ``tmp_path/install``, as a ROS user's workspace would (about 20 s); returns
    ``(src, files of the copy before the build, the environment colcon ran in,
    seconds)``. Shared with test_ros2_cli.py, which launches from that install."""
    colcon = PREFIX / 'bin' / 'colcon'
    assert colcon.is_file(), 'colcon is not installed in the venv: run make venv'
    src = tmp_path / 'src'
    shutil.copytree(REPO, src, ignore=_NOT_SOURCE, symlinks=True)
    before = _files_under(src)

    env = dict(ros_env)
    env.update({
        'AMENT_PREFIX_PATH': str(PREFIX),
        'CMAKE_PREFIX_PATH': str(PREFIX),
        'PATH': os.pathsep.join([str(PREFIX / 'bin'), env.get('PATH', '')]),
        'COLCON_HOME': str(tmp_path / 'colcon_home'),  # no user defaults.yaml
    })
    for var in ('COLCON_PREFIX_PATH', 'PYTHONPATH'):
        env.pop(var, None)
    cmd = [str(colcon), '--log-base', str(tmp_path / 'log'), 'build',
           '--base-paths', str(src), str(src / 'hosm_ros_msgs'),
           '--build-base', str(tmp_path / 'build'),
           '--install-base', str(tmp_path / 'install'),
           '--event-handlers', 'console_direct-', 'console_cohesion+',
           '--cmake-args', f'-DPython3_EXECUTABLE={sys.executable}', '-DBUILD_TESTING=OFF']
    start = time.monotonic()
    result = subprocess.run(cmd, cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
                            capture_output=True, text=True, timeout=600)
    elapsed = time.monotonic() - start
    assert result.returncode == 0, (
        f'colcon build failed after {elapsed:.1f} s:\n{result.stdout[-6000:]}\n'
        f'{result.stderr[-6000:]}')
    assert 'Summary: 2 packages finished' in result.stdout, result.stdout[-3000:]
    return src, before, env, elapsed


@pytest.mark.slow
def test_colcon_build(tmp_path, ros_env):
    """colcon builds both packages as a ROS user's workspace would (about 20 s)."""
    src, before, env, elapsed = colcon_build(tmp_path, ros_env)

    install = tmp_path / 'install'
    controller = install / 'hosm_ros' / 'lib' / 'hosm_ros' / 'controller'
    assert controller.is_file() and os.access(controller, os.X_OK)
    assert (install / 'hosm_ros' / 'share' / 'ament_index' / 'resource_index' /
            'packages' / 'hosm_ros').is_file()
    assert (install / 'hosm_ros' / 'share' / 'hosm_ros' / 'package.xml').is_file()
    site = install / 'hosm_ros_msgs' / 'lib' / PY_VERSION / 'site-packages'
    assert (site / 'hosm_ros_msgs' / 'msg' / '__init__.py').is_file()
    assert list((site / 'hosm_ros_msgs').glob('hosm_ros_msgs_s__rosidl_typesupport_c*.so'))

    # The colcon-built interface package works on its own, not the venv's copy.
    check = ('import hosm_ros_msgs, rclpy.serialization as s;'
             'from hosm_ros_msgs.msg import ValveCommand as V;'
             'm = V(sample=7, u_p=1.5, u_n=-1.5);'
             'assert s.deserialize_message(s.serialize_message(m), V) == m;'
             'print(hosm_ros_msgs.__file__)')
    run_env = dict(env)
    run_env['PYTHONPATH'] = str(site)
    run_env['LD_LIBRARY_PATH'] = os.pathsep.join(
        [str(install / 'hosm_ros_msgs' / 'lib'), env.get('LD_LIBRARY_PATH', '')])
    used = subprocess.run([sys.executable, '-c', check], env=run_env, capture_output=True,
                          text=True, timeout=60)
    assert used.returncode == 0, used.stderr
    assert pathlib.Path(used.stdout.strip()).is_relative_to(site)

    # Whatever colcon left in the source tree must be something git ignores.
    written = sorted(str(p) for p in _files_under(src) - before)
    if written and shutil.which('git') and (REPO / '.git').exists():
        ignored = subprocess.run(['git', '-C', str(REPO), 'check-ignore', '--no-index',
                                  '--stdin'], input='\n'.join(written), text=True,
                                 capture_output=True).stdout.split()
        assert sorted(set(written) - set(ignored)) == [], 'colcon wrote files git tracks'
    print(f'colcon build: {elapsed:.1f} s')


# --- no ROS in the core ----------------------------------------------------------

CORE = REPO / 'hosm_ros' / 'core'


def _is_ros_module(name):
    top = name.split('.')[0]
    return top == 'rclpy' or top.endswith('_msgs') or top.startswith('rosidl_')


def ros_imports(source, filename='<string>'):
    """``(line, module)`` of every ROS import in ``source``: rclpy, *_msgs, rosidl_*.

    Covers ``import x``, ``from x import y`` and calls of ``__import__`` or
    ``importlib.import_module`` with a literal name.
    """
    found = []
    for node in ast.walk(ast.parse(source, filename=filename)):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif (isinstance(node, ast.Call) and node.args
              and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Name) and node.func.id == '__import__')
                   or (isinstance(node.func, ast.Attribute)
                       and node.func.attr == 'import_module'))):
            names = [node.args[0].value]
        found += [(node.lineno, name) for name in names if _is_ros_module(name)]
    return sorted(found)


def test_ros_import_checker_catches_imports():
    source = ('import os\nimport rclpy\nfrom std_msgs.msg import Header\n'
              'from . import plant\nimport numpy as np, hosm_ros_msgs.msg\n'
              'from rclpy.node import Node\nimportlib.import_module("rosgraph_msgs.msg")\n'
              'def f():\n    import diagnostic_msgs\n')
    assert ros_imports(source) == [(2, 'rclpy'), (3, 'std_msgs.msg'), (5, 'hosm_ros_msgs.msg'),
                                   (6, 'rclpy.node'), (7, 'rosgraph_msgs.msg'),
                                   (9, 'diagnostic_msgs')]
    assert ros_imports('import numpy\nfrom .msgs import x\nimport hosm_ros.core\n') == []


def _core_files():
    """The core's modules; the core moved or emptied is a failure, not a pass."""
    files = sorted(CORE.rglob('*.py'))
    assert {'control.py', 'gains.py', 'plant.py'} <= {p.name for p in files}, CORE
    return files


def test_core_imports_no_ros():
    """No module under hosm_ros/core imports rclpy or a message package."""
    files = _core_files()
    offenders = []
    for path in files:
        for line, module in ros_imports(path.read_text(encoding='utf-8'), str(path)):
            offenders.append(f'{path.relative_to(REPO)}:{line}: imports {module}')
    assert offenders == [], 'the core must stay ROS-free:\n' + '\n'.join(offenders)


def test_core_loads_no_ros_transitively(ros_env):
    """Importing every core module, in a fresh interpreter, loads no ROS module."""
    modules = ['.'.join(p.relative_to(REPO).with_suffix('').parts).removesuffix('.__init__')
               for p in _core_files()]
    check = ('import importlib, sys\n'
             f'for m in {modules!r}:\n'
             '    importlib.import_module(m)\n'
             'bad = sorted(n for n in sys.modules if n.split(".")[0] == "rclpy"\n'
             '             or n.split(".")[0].endswith("_msgs"))\n'
             'print(" ".join(bad))\n')
    result = subprocess.run([sys.executable, '-c', check], cwd=REPO, env=ros_env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.split() == [], f'core loads ROS modules: {result.stdout}'

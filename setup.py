"""hosm_ros: an ament_python package, installable with pip or built by colcon."""

from pathlib import Path

from setuptools import find_packages, setup

package_name = 'hosm_ros'
here = Path(__file__).resolve().parent


def _files(pattern):
    """Files matching ``pattern`` under this directory, as relative paths (sorted)."""
    return sorted(str(p.relative_to(here)) for p in here.glob(pattern) if p.is_file())


data_files = [
    ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
    ('share/' + package_name, ['package.xml']),
]
for target, pattern in (('share/' + package_name + '/config', 'config/*.yaml'),
                        ('share/' + package_name + '/config', 'config/*.csv'),
                        ('share/' + package_name + '/config', 'config/*.xml'),
                        ('share/' + package_name + '/launch', 'launch/*.py')):
    files = _files(pattern)
    if files:
        data_files.append((target, files))

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(include=[package_name, package_name + '.*'],
                           exclude=['test', 'test.*']),
    data_files=data_files,
    # scipy is not listed: only the off-line gain generator (hosm-gains) needs it.
    install_requires=['numpy', 'pyyaml'],
    python_requires='>=3.10',
    zip_safe=True,
    maintainer='hosm_ros maintainers',
    maintainer_email='hosm-ros@example.com',
    description='Higher-order sliding mode control of a pneumatic actuator on ROS 2 Jazzy',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'hosm-gains = hosm_ros.cli.gains:main',
            'hosm-sim = hosm_ros.cli.sim:main',
            'hosm-sweep = hosm_ros.cli.sweep:main',
            'hosm-bringup = hosm_ros.bringup:main',
            'plant_simulator = hosm_ros.entry:plant_simulator',
            'controller = hosm_ros.entry:controller',
            'reference = hosm_ros.entry:reference',
            'bag_recorder = hosm_ros.entry:bag_recorder',
            'hosm-analyze = hosm_ros.cli.analyze:main',
            'hosm-replay = hosm_ros.cli.replay:main',
            'hosm-tune = hosm_ros.cli.tune:main',
            'hosm-bag = hosm_ros.cli.bag:main',
            'hosm-diagnostics = hosm_ros.cli.diagnostics:main',
            'bag_player = hosm_ros.entry:bag_player',
            'hardware_driver = hosm_ros.entry:hardware_driver',
            'fake_daq = hosm_ros.entry:fake_daq',
        ],
    },
)

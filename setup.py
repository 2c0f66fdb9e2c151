"""Packaging for ude_piezo_control: an ament_python package that also installs with pip."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'ude_piezo_control'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*.yaml'))),
    ],
    python_requires='>=3.10',
    # What the package imports at run time (test/unit/test_declared_dependencies.py checks it):
    # python-control for `ude-piezo design`, rosbags for bag schemas and diagnostics (compressed
    # MCAP chunks are mcap's job: it requires zstandard and lz4). ROS packages come from ROS
    # (package.xml).
    install_requires=[
        'numpy',
        'scipy',
        'numba',
        'PyYAML',
        'mcap',
        'rosbags',
        'control',
        'matplotlib',
        'tqdm',
    ],
    extras_require={
        'test': ['pytest', 'hypothesis', 'mcap-ros2-support'],
    },
    zip_safe=True,
    maintainer='ude_piezo_control developers',
    maintainer_email='dev@ude-piezo-control.invalid',
    description='Output-feedback UDE control of a simulated piezoelectric nanopositioning stage.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'ude-piezo = ude_piezo_control.cli:main',
            'plant_node = ude_piezo_control.nodes.plant_node:main',
            'reference_node = ude_piezo_control.nodes.reference_node:main',
            'controller_node = ude_piezo_control.nodes.controller_node:main',
            'recorder_node = ude_piezo_control.nodes.recorder_node:main',
            'excitation_node = ude_piezo_control.nodes.excitation_node:main',
        ],
    },
)

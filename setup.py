from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'paramlearn_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={f'{PACKAGE}.nodes': ['fastdds_profile.xml'],
                  # built by make
                  f'{PACKAGE}.core.sim': ['_rollout.so', '_tangent.so', '_posterior.so']},
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml')),
        (f'share/{PACKAGE}/config/urdf', glob('config/urdf/*.urdf')),
    ],
    install_requires=['setuptools', 'numpy', 'scipy', 'matplotlib', 'pin'],
    extras_require={
        'robots': ['example-robot-data==6.0.0'],
        'test': ['pytest', 'flake8'],
    },
    zip_safe=True,
    maintainer='paramlearn_ros developers',
    maintainer_email='dev@paramlearn.invalid',
    description='Learning control of redundant robots in a parameterized control space.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            f'learner = {PACKAGE}.nodes.learner_node:main',
            f'knowledge_store = {PACKAGE}.nodes.knowledge_store_node:main',
            f'simulator = {PACKAGE}.nodes.simulator_node:main',
            f'jtc_arm = {PACKAGE}.nodes.jtc_arm_node:main',
            f'paramlearn = {PACKAGE}.cli.main:main',
        ],
    },
)

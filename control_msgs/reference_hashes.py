#!/usr/bin/env python3
"""Type hashes (RIHS01) of the complete upstream control_msgs, built as ours is.

Clones a branch of ros-controls/control_msgs (default ``jazzy``), builds and installs its
whole ``control_msgs`` package, unchanged, into a prefix of its own under ``--work`` with the
rosidl wheels of the venv (as the Makefile builds ours, except that the wheels' include-path
fix is injected through ``CMAKE_PROJECT_control_msgs_INCLUDE`` so upstream's CMakeLists.txt
stays as it is), then writes every type hash of the generated type descriptions
(``share/control_msgs/<kind>/<Type>.json``, key ``type_hashes``) to ``--out`` as JSON, with the
repository, branch, commit, release version and the generator's version they came from.

Usage (from the repository root, 2-4 min on 2 cores)::

    .venv/bin/python control_msgs/reference_hashes.py \\
        --out test/data/control_msgs_jazzy_hashes.json
"""

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ElementTree

HERE = pathlib.Path(__file__).resolve().parent
KINDS = ('msg', 'srv', 'action')


def package_version(package_xml):
    """The <version> of a package.xml."""
    return ElementTree.parse(package_xml).getroot().findtext('version').strip()


def run(command, log, **kwargs):
    """Run ``command``, its output appended to ``log``; on failure print the log and raise."""
    with open(log, 'a') as out:
        result = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, **kwargs)
    if result.returncode != 0:
        sys.stderr.write(pathlib.Path(log).read_text())
        raise SystemExit(f'failed ({result.returncode}): {" ".join(map(str, command))}')


def release_tag(upstream, version, commit):
    """``version`` if the upstream tag of that name points at ``commit``, else None."""
    listing = subprocess.run(
        ['git', 'ls-remote', '--tags', upstream, f'refs/tags/{version}',
         f'refs/tags/{version}^{{}}'], check=True, capture_output=True, text=True).stdout
    commits = {line.split()[0] for line in listing.splitlines()}
    return version if commit in commits else None


def build(source, prefix, venv, log):
    """Configure, build and install the ament_cmake package ``source`` into ``prefix``."""
    hook = prefix.parent / 'wheel_include_dirs_hook.cmake'
    hook.write_text(f'include({HERE / "cmake" / "wheel_include_dirs.cmake"})\n'
                    'cmake_language(DEFER CALL replace_wheel_include_dirs)\n')
    environment = dict(os.environ, PATH=f'{venv}/bin:{os.environ["PATH"]}',
                       AMENT_PREFIX_PATH=str(venv))
    build_dir = prefix.parent / 'build'
    run(['cmake', '-S', source, '-B', build_dir, f'-DCMAKE_INSTALL_PREFIX={prefix}',
         f'-DCMAKE_PREFIX_PATH={venv}', f'-DPython3_EXECUTABLE={venv}/bin/python',
         '-DBUILD_TESTING=OFF', f'-DCMAKE_PROJECT_control_msgs_INCLUDE={hook}'],
        log, env=environment)
    run(['cmake', '--build', build_dir, '-j', '2'], log, env=environment)
    run(['cmake', '--install', build_dir], log, env=environment)


def type_hashes(share):
    """{type name: RIHS01 string} of every type description under ``share``."""
    hashes = {}
    for kind in KINDS:
        for description in sorted((share / kind).glob('*.json')):
            for entry in json.loads(description.read_text())['type_hashes']:
                hashes[entry['type_name']] = entry['hash_string']
    return dict(sorted(hashes.items()))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--upstream', default='https://github.com/ros-controls/control_msgs',
                        help='git repository (URL or local path) of control_msgs')
    parser.add_argument('--repository', default=None,
                        help='repository URL to record (default: --upstream; set it when '
                        '--upstream is a local mirror of it)')
    parser.add_argument('--branch', default='jazzy', help='branch to build (default: jazzy)')
    parser.add_argument('--venv', type=pathlib.Path, default=HERE.parent / '.venv',
                        help='prefix with the rosidl wheels (default: the repository .venv)')
    parser.add_argument('--work', type=pathlib.Path, default=None,
                        help='directory for the clone, build and prefix (default: a new one '
                        'under the temporary directory, kept)')
    parser.add_argument('--out', type=pathlib.Path, required=True, help='JSON file to write')
    args = parser.parse_args(argv)

    venv = args.venv.resolve()
    work = args.work or pathlib.Path(tempfile.mkdtemp(prefix='control_msgs_reference_'))
    work.mkdir(parents=True, exist_ok=True)
    log = work / 'build.log'
    clone = work / 'upstream'
    run(['git', 'clone', '--quiet', '--depth', '1', '--branch', args.branch, args.upstream,
         clone], log)
    commit = subprocess.run(['git', '-C', clone, 'rev-parse', 'HEAD'], check=True,
                            capture_output=True, text=True).stdout.strip()
    source = clone / 'control_msgs'
    version = package_version(source / 'package.xml')
    prefix = work / 'prefix'
    build(source, prefix, venv, log)
    generator = venv / 'share' / 'rosidl_generator_type_description' / 'package.xml'
    reference = {
        'description': 'RIHS01 type hashes of every type of the complete upstream control_msgs '
                       'package, built with the rosidl wheels of the venv '
                       '(control_msgs/reference_hashes.py)',
        'repository': args.repository or args.upstream,
        'branch': args.branch,
        'commit': commit,
        'version': version,
        'release_tag': release_tag(args.upstream, version, commit),
        'rosidl_generator_type_description': package_version(generator),
        'type_hashes': type_hashes(prefix / 'share' / 'control_msgs'),
    }
    args.out.write_text(json.dumps(reference, indent=2) + '\n')
    print(f'{len(reference["type_hashes"])} type hashes of control_msgs {version} '
          f'({commit}) -> {args.out}; build in {work}')


if __name__ == '__main__':
    main()

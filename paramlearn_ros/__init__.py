"""paramlearn_ros: learning control of redundant arms in a parameterized control space.

Importing the package caps BLAS at one thread unless the caller chose otherwise: the
optimizers solve many tiny problems, for which threaded BLAS on a small machine is about
two orders of magnitude slower. This must happen before numpy is first imported.
"""

import os

for _variable in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_variable, '1')

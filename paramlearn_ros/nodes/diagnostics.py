"""Status messages: one DiagnosticStatus with key/value strings, as every node publishes
its status."""

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

LEVELS = {'ok': DiagnosticStatus.OK, 'warn': DiagnosticStatus.WARN,
          'error': DiagnosticStatus.ERROR}


def diagnostic(name, level, message, values, stamp, hardware_id=''):
    """A DiagnosticArray holding one status with ``values`` as key/value strings."""
    status = DiagnosticStatus(level=LEVELS[level], name=name, message=message,
                              hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=_text(v)) for k, v in values.items()]
    array = DiagnosticArray()
    array.header.stamp = stamp
    array.status = [status]
    return array


def _text(value):
    if isinstance(value, (list, tuple, np.ndarray)):
        return '[' + ', '.join(_text(v) for v in value) + ']'
    if isinstance(value, (float, np.floating)):
        return f'{float(value):.10g}'
    return str(value)

/* Python's repr() of a float, for messages that read as the Python FMUs' and the Python controller's. */
#ifndef UAVMPC_PYREPR_H
#define UAVMPC_PYREPR_H

/* repr(x) of the Python float x ("0.1", "1e-05", "75.0", "-inf", "nan") into buf (at least 32
 * bytes): the shortest digits that read back as x, in Python's notation. Returns buf. */
const char *py_float_repr(double x, char *buf);

#endif

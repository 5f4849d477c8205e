/*
 * pythonfmu_proxy.c - FMI 2.0 co-simulation proxy in front of a pythonfmu binary (Linux).
 *
 * Why: the Linux binary of pythonfmu leaves every Python symbol undefined. In a Python host
 * (fmpy, ...) the process already has them; a C or C++ host that is not Python fails to load
 * the binary ("undefined symbol: _Py_NoneStruct"), and even when Python is preloaded, the
 * embedded interpreter guesses its home from whatever python3 is on PATH and does not see the
 * environment that holds numpy, scipy and osqp.
 *
 * What: fmu_src/build.py compiles this file into binaries/linux64/<model>.so and renames the
 * pythonfmu binary to <model>.pythonfmu.so next to it. The proxy exports the same FMI 2.0
 * functions. On the first fmi2Instantiate it
 *
 *   1. leaves everything alone if Python is already in the process (a Python host, or a
 *      second FMU of the same kind): the pythonfmu binary behaves exactly as before;
 *   2. otherwise loads the shared libpython of the interpreter that built the FMU with
 *      RTLD_GLOBAL (so that extension modules such as numpy find the Python symbols) and
 *      initialises it as if that interpreter (a virtual environment's python is fine) had
 *      been started: sys.executable, sys.prefix and site-packages come from it. It sets no
 *      environment variable, keeps the host's locale and signal handlers (UTF-8 mode; no
 *      Python signal handlers, and the host's SIGINT handler is put back after importing
 *      the signal module, which would otherwise take it), and honours PYTHONHOME /
 *      PYTHONPATH if the user set them.
 *      The site-packages folders recorded at build time are added to sys.path when missing;
 *   3. loads <model>.pythonfmu.so and forwards every call to it.
 *
 * A failure is reported through the logger of fmi2Instantiate (which then returns NULL).
 * Python is never finalised (numpy cannot be imported again after Py_Finalize), as with pythonfmu itself
 * when it did not start the interpreter.
 *
 * The configuration comes from proxy_config.h, written by the build:
 *   PROXY_LIBPYTHON    absolute path of the build interpreter's shared libpython
 *   PROXY_EXECUTABLE   sys.executable of the build interpreter
 *   PROXY_BACKEND      file name of the pythonfmu binary, in the folder of this library
 *   PROXY_SITE_DIRS    comma-terminated list of string literals (site-packages folders)
 *
 * Python.h is included for the layout of PyConfig only: no Python symbol is linked (the
 * build links with -Wl,--no-undefined), all are looked up with dlsym at run time.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <dlfcn.h>
#include <limits.h>
#include <pthread.h>
#include <signal.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "proxy_config.h"

#define EXPORT __attribute__((visibility("default")))

/* --- FMI 2.0 types (fmi2TypesPlatform.h, fmi2FunctionTypes.h) ------------------------- */

typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef void *fmi2FMUstate;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Integer;
typedef int fmi2Boolean;
typedef char fmi2Char;
typedef const fmi2Char *fmi2String;
typedef char fmi2Byte;

typedef enum { fmi2OK, fmi2Warning, fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending } fmi2Status;
typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;
typedef enum { fmi2DoStepStatus, fmi2PendingStatus, fmi2LastSuccessfulTime, fmi2Terminated } fmi2StatusKind;

typedef void (*fmi2CallbackLogger)(fmi2ComponentEnvironment, fmi2String, fmi2Status, fmi2String, fmi2String, ...);
typedef void *(*fmi2CallbackAllocateMemory)(size_t, size_t);
typedef void (*fmi2CallbackFreeMemory)(void *);
typedef void (*fmi2StepFinished)(fmi2ComponentEnvironment, fmi2Status);

typedef struct {
    const fmi2CallbackLogger logger;
    const fmi2CallbackAllocateMemory allocateMemory;
    const fmi2CallbackFreeMemory freeMemory;
    const fmi2StepFinished stepFinished;
    const fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

/* --- the forwarded functions: return type, name, parameters, arguments ---------------- */

#define VR const fmi2ValueReference
#define PROXY_STATUS_FUNCTIONS(X)                                                                                   \
    X(fmi2SetDebugLogging, (fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]), (c, on, n, cat))    \
    X(fmi2SetupExperiment, (fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real t0, fmi2Boolean sd, fmi2Real t1), \
      (c, td, tol, t0, sd, t1))                                                                                     \
    X(fmi2EnterInitializationMode, (fmi2Component c), (c))                                                          \
    X(fmi2ExitInitializationMode, (fmi2Component c), (c))                                                           \
    X(fmi2Terminate, (fmi2Component c), (c))                                                                        \
    X(fmi2Reset, (fmi2Component c), (c))                                                                            \
    X(fmi2GetReal, (fmi2Component c, VR vr[], size_t n, fmi2Real v[]), (c, vr, n, v))                              \
    X(fmi2GetInteger, (fmi2Component c, VR vr[], size_t n, fmi2Integer v[]), (c, vr, n, v))                        \
    X(fmi2GetBoolean, (fmi2Component c, VR vr[], size_t n, fmi2Boolean v[]), (c, vr, n, v))                        \
    X(fmi2GetString, (fmi2Component c, VR vr[], size_t n, fmi2String v[]), (c, vr, n, v))                          \
    X(fmi2SetReal, (fmi2Component c, VR vr[], size_t n, const fmi2Real v[]), (c, vr, n, v))                        \
    X(fmi2SetInteger, (fmi2Component c, VR vr[], size_t n, const fmi2Integer v[]), (c, vr, n, v))                  \
    X(fmi2SetBoolean, (fmi2Component c, VR vr[], size_t n, const fmi2Boolean v[]), (c, vr, n, v))                  \
    X(fmi2SetString, (fmi2Component c, VR vr[], size_t n, const fmi2String v[]), (c, vr, n, v))                    \
    X(fmi2GetFMUstate, (fmi2Component c, fmi2FMUstate * s), (c, s))                                                \
    X(fmi2SetFMUstate, (fmi2Component c, fmi2FMUstate s), (c, s))                                                  \
    X(fmi2FreeFMUstate, (fmi2Component c, fmi2FMUstate * s), (c, s))                                               \
    X(fmi2SerializedFMUstateSize, (fmi2Component c, fmi2FMUstate s, size_t * n), (c, s, n))                        \
    X(fmi2SerializeFMUstate, (fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n), (c, s, b, n))              \
    X(fmi2DeSerializeFMUstate, (fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate * s), (c, b, n, s))    \
    X(fmi2GetDirectionalDerivative,                                                                                 \
      (fmi2Component c, VR u[], size_t nu, VR k[], size_t nk, const fmi2Real dk[], fmi2Real du[]),                  \
      (c, u, nu, k, nk, dk, du))                                                                                    \
    X(fmi2SetRealInputDerivatives, (fmi2Component c, VR vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]), \
      (c, vr, n, o, v))                                                                                             \
    X(fmi2GetRealOutputDerivatives, (fmi2Component c, VR vr[], size_t n, const fmi2Integer o[], fmi2Real v[]),      \
      (c, vr, n, o, v))                                                                                             \
    X(fmi2DoStep, (fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean keep), (c, t, h, keep))                     \
    X(fmi2CancelStep, (fmi2Component c), (c))                                                                       \
    X(fmi2GetStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Status * v), (c, k, v))                         \
    X(fmi2GetRealStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Real * v), (c, k, v))                       \
    X(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Integer * v), (c, k, v))                 \
    X(fmi2GetBooleanStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Boolean * v), (c, k, v))                 \
    X(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind k, fmi2String * v), (c, k, v))

#define DECLARE_POINTER(name, params, args) fmi2Status(*name) params;

static struct {
    fmi2Component (*fmi2Instantiate)(fmi2String, fmi2Type, fmi2String, fmi2String, const fmi2CallbackFunctions *,
                                     fmi2Boolean, fmi2Boolean);
    void (*fmi2FreeInstance)(fmi2Component);
    PROXY_STATUS_FUNCTIONS(DECLARE_POINTER)
} backend;

/* --- loading ---------------------------------------------------------------------------- */

static pthread_mutex_t load_lock = PTHREAD_MUTEX_INITIALIZER;
static int load_state; /* 0: not tried, 1: loaded, -1: failed (Python cannot be started twice) */
static char load_error[4096];

#define FAIL(...)                                    \
    do {                                             \
        snprintf(err, err_size, __VA_ARGS__);        \
        return 0;                                    \
    } while (0)

#define PYSYM(var, name)                                                                                  \
    do {                                                                                                  \
        *(void **)(&var) = dlsym(py, name);                                                               \
        if (var == NULL) FAIL("%s has no symbol %s (not the Python this FMU was built with?)", PROXY_LIBPYTHON, name); \
    } while (0)

/* The message of a failed PyStatus. */
static int status_failed(int (*exception)(PyStatus), PyStatus st, const char *what, char *err, size_t err_size)
{
    if (!exception(st)) return 0;
    snprintf(err, err_size, "%s failed: %s%s%s (Python %s, executable %s)", what, st.func ? st.func : "",
             st.func ? ": " : "", st.err_msg ? st.err_msg : "exit requested", PROXY_LIBPYTHON, PROXY_EXECUTABLE);
    return 1;
}

/* Start the build interpreter in this process; 1 on success. Returns with the GIL released. */
static int start_python(void *py, char *err, size_t err_size)
{
    __typeof__(&PyPreConfig_InitPythonConfig) pre_init_config;
    __typeof__(&Py_PreInitialize) pre_initialize;
    __typeof__(&PyConfig_InitPythonConfig) init_config;
    __typeof__(&PyConfig_SetBytesString) set_bytes_string;
    __typeof__(&PyConfig_Clear) config_clear;
    __typeof__(&Py_InitializeFromConfig) initialize;
    __typeof__(&PyStatus_Exception) exception;
    __typeof__(&PyEval_SaveThread) save_thread;
    __typeof__(&PySys_GetObject) sys_get_object;
    __typeof__(&PyUnicode_DecodeFSDefault) decode_fs;
    __typeof__(&PySequence_Contains) contains;
    __typeof__(&PyImport_ImportModule) import_module;
    __typeof__(&PyObject_CallMethod) call_method;
    __typeof__(&Py_DecRef) decref;
    __typeof__(&PyErr_Occurred) err_occurred;
    __typeof__(&PyErr_Print) err_print;
    PYSYM(pre_init_config, "PyPreConfig_InitPythonConfig");
    PYSYM(pre_initialize, "Py_PreInitialize");
    PYSYM(init_config, "PyConfig_InitPythonConfig");
    PYSYM(set_bytes_string, "PyConfig_SetBytesString");
    PYSYM(config_clear, "PyConfig_Clear");
    PYSYM(initialize, "Py_InitializeFromConfig");
    PYSYM(exception, "PyStatus_Exception");
    PYSYM(save_thread, "PyEval_SaveThread");
    PYSYM(sys_get_object, "PySys_GetObject");
    PYSYM(decode_fs, "PyUnicode_DecodeFSDefault");
    PYSYM(contains, "PySequence_Contains");
    PYSYM(import_module, "PyImport_ImportModule");
    PYSYM(call_method, "PyObject_CallMethod");
    PYSYM(decref, "Py_DecRef");
    PYSYM(err_occurred, "PyErr_Occurred");
    PYSYM(err_print, "PyErr_Print");

    /* UTF-8 mode, and the host's locale is left alone (no setlocale, no LC_CTYPE coercion). */
    PyPreConfig pre;
    pre_init_config(&pre);
    pre.utf8_mode = 1;
    pre.configure_locale = 0;
    pre.coerce_c_locale = 0;
    pre.coerce_c_locale_warn = 0;
    if (status_failed(exception, pre_initialize(&pre), "Py_PreInitialize", err, err_size)) return 0;

    struct sigaction host_sigint;
    sigaction(SIGINT, NULL, &host_sigint);

    PyConfig config;
    init_config(&config);
    config.install_signal_handlers = 0; /* SIGINT stays the host's */
    config.parse_argv = 0;
    /* As if the build interpreter had been started: a virtual environment's pyvenv.cfg is read,
     * so sys.prefix and site-packages are the ones the FMU was built with. */
    if (status_failed(exception, set_bytes_string(&config, &config.executable, PROXY_EXECUTABLE),
                      "PyConfig_SetBytesString(executable)", err, err_size)) {
        config_clear(&config);
        return 0;
    }
    PyStatus st = initialize(&config);
    config_clear(&config);
    if (status_failed(exception, st, "Py_InitializeFromConfig", err, err_size)) return 0;

    /* The site-packages folders recorded at build time, when missing (e.g. PYTHONHOME set). */
    static const char *const site_dirs[] = {PROXY_SITE_DIRS NULL};
    PyObject *sys_path = sys_get_object("path"); /* borrowed */
    PyObject *site = NULL;
    for (size_t i = 0; sys_path != NULL && site_dirs[i] != NULL; ++i) {
        PyObject *dir = decode_fs(site_dirs[i]);
        if (dir == NULL) break;
        if (contains(sys_path, dir) == 0) {
            if (site == NULL) site = import_module("site");
            if (site != NULL) decref(call_method(site, "addsitedir", "O", dir));
        }
        decref(dir);
    }
    decref(site);
    if (err_occurred() != NULL) err_print(); /* reported on stderr and cleared; importing will tell more */

    /* Importing the signal module installs Python's SIGINT handler even with
     * install_signal_handlers = 0; import it now and give SIGINT back to the host. */
    decref(import_module("_signal"));
    if (err_occurred() != NULL) err_print();
    sigaction(SIGINT, &host_sigint, NULL);

    save_thread(); /* pythonfmu takes the GIL with PyGILState_Ensure on every call */
    return 1;
}

/* Make sure the Python C API is in the process; 1 on success. */
static int ensure_python(char *err, size_t err_size)
{
    if (dlsym(RTLD_DEFAULT, "Py_IsInitialized") != NULL) return 1; /* Python host: hands off */
    void *py = dlopen(PROXY_LIBPYTHON, RTLD_NOW | RTLD_GLOBAL);
    if (py == NULL)
        FAIL("cannot load %s, the Python library of the interpreter that built this FMU (%s): %s. "
             "A host that is not Python needs that interpreter, with numpy, scipy and osqp, "
             "where it was at build time (see resources/python_env.json).",
             PROXY_LIBPYTHON, PROXY_EXECUTABLE, dlerror());
    int (*is_initialized)(void);
    PYSYM(is_initialized, "Py_IsInitialized");
    if (is_initialized()) return 1; /* started by someone else, who loaded it locally */
    return start_python(py, err, err_size);
}

#define RESOLVE(name, params, args)                                                   \
    *(void **)(&backend.name) = dlsym(handle, #name);                                 \
    if (backend.name == NULL) FAIL("%s does not export %s: %s", path, #name, dlerror());

static int load(char *err, size_t err_size)
{
    Dl_info self;
    char file[PATH_MAX], path[PATH_MAX + 256];
    if (!dladdr((void *)&load, &self) || self.dli_fname == NULL) FAIL("cannot locate the FMU binary itself");
    if (realpath(self.dli_fname, file) == NULL) snprintf(file, sizeof file, "%s", self.dli_fname);
    char *slash = strrchr(file, '/');
    if (slash != NULL)
        *slash = '\0';
    else
        snprintf(file, sizeof file, ".");
    snprintf(path, sizeof path, "%s/%s", file, PROXY_BACKEND);

    if (!ensure_python(err, err_size)) return 0;
    void *handle = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (handle == NULL) FAIL("cannot load the pythonfmu binary %s: %s", path, dlerror());
    RESOLVE(fmi2Instantiate, , )
    RESOLVE(fmi2FreeInstance, , )
    PROXY_STATUS_FUNCTIONS(RESOLVE)
    return 1;
}

static int loaded(void)
{
    pthread_mutex_lock(&load_lock);
    if (load_state == 0) load_state = load(load_error, sizeof load_error) ? 1 : -1;
    int ok = load_state == 1;
    pthread_mutex_unlock(&load_lock);
    return ok;
}

/* --- exported FMI 2.0 functions --------------------------------------------------------- */

EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }

EXPORT const char *fmi2GetVersion(void) { return "2.0"; }

EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                     fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                                     fmi2Boolean visible, fmi2Boolean loggingOn)
{
    if (!loaded()) {
        if (functions != NULL && functions->logger != NULL)
            functions->logger(functions->componentEnvironment, instanceName ? instanceName : "", fmi2Error,
                              "logStatusError", "%s", load_error);
        else
            fprintf(stderr, "%s: %s\n", instanceName ? instanceName : "fmi2Instantiate", load_error);
        return NULL;
    }
    return backend.fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, functions, visible,
                                   loggingOn);
}

EXPORT void fmi2FreeInstance(fmi2Component c)
{
    if (backend.fmi2FreeInstance != NULL) backend.fmi2FreeInstance(c);
}

#define DEFINE_WRAPPER(name, params, args)                  \
    EXPORT fmi2Status name params                           \
    {                                                       \
        if (backend.name == NULL) return fmi2Error;         \
        return backend.name args;                           \
    }

PROXY_STATUS_FUNCTIONS(DEFINE_WRAPPER)

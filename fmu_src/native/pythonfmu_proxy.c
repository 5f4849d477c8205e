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
 *   1. starts nothing if Python is already in the process (a Python host, or a second FMU
 *      of the same kind): the calls go to the pythonfmu binary as they are (apart from the
 *      failed initialisation below);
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
 * Failed initialisation. pythonfmu turns every Python exception into fmi2Fatal; our adapters
 * reject a bad parameter or an inconsistent mission by logging an fmi2Error message (variable,
 * value, allowed range) and raising from exit_initialization_mode. So that the host sees
 * fmi2Error, as FMI 2.0 intends for invalid parameters, each instance is a small ProxyInstance
 * record (the fmi2Component the host sees) wrapping pythonfmu's instance, and pythonfmu gets a
 * copy of the host's callbacks in which the logger (and stepFinished, if any) is the proxy's:
 * it formats the variadic message with vsnprintf and forwards it as "%s" to the host's logger
 * with the host's componentEnvironment and instance name, and status and category unchanged. While
 * fmi2SetupExperiment, fmi2EnterInitializationMode or fmi2ExitInitializationMode runs, the
 * proxy notes whether an fmi2Error message was logged. If so and the call returns fmi2Fatal,
 *
 *   - the call returns fmi2Error instead, and pythonfmu's follow-up report of the exception
 *     ("Fatal py exception encountered: ...", logged with fmi2Fatal status) is forwarded with
 *     fmi2Error status;
 *   - the instance is marked "failed initialisation": every later call except
 *     fmi2FreeInstance returns fmi2Error with a logged message saying so, without reaching
 *     pythonfmu (fmi2Reset included: FMI 2.0 allows it after fmi2Error, but pythonfmu has
 *     already released the instance's Python objects, so a reset is refused with a message
 *     and the host has to free the instance and instantiate a new one);
 *   - fmi2FreeInstance does not call pythonfmu, whose fmi2FreeInstance crashes the process
 *     after that fatal (it releases those Python objects a second time). The pythonfmu
 *     instance and its ProxyInstance record are leaked on purpose (about 30 KiB per failed
 *     initialisation, measured), and other instances in the process keep working.
 *
 * A genuine fatal (no fmi2Error message logged first in that call) stays fmi2Fatal and the
 * instance is forwarded as before (after fmi2Fatal FMI 2.0 allows no further call).
 *
 * Recycled instances. pythonfmu 0.7 compiles and executes the slave's script again at every
 * fmi2Instantiate and never releases that execution (module namespace, class, functions,
 * code objects: about 40 KiB for the controller), and it inserts the resources folder into
 * sys.path once more each time: a process that instantiates and frees FMUs in a loop grows
 * without bound. pythonfmu's fmi2Reset, by contrast, only creates a new slave object from the
 * class it already has. So fmi2FreeInstance keeps the pythonfmu instance: it resets it at once
 * (which releases the slave object, the controller and its solver) and puts the record in a
 * pool; fmi2Instantiate takes a pooled record with the same resource location and visible flag
 * when there is one and hands it to the host as a new instance. The host cannot tell the
 * difference: the record gets the host's instance name, callbacks and logging settings, and
 * every message goes out under the current instance name (pythonfmu still knows the first
 * one). The pool holds at most as many records as were alive at the same time, so memory is
 * bounded by the peak number of instances. The library is linked with -z nodelete, so that the
 * pool (and the loaded pythonfmu binary) survives a host that unloads the FMU's binary after
 * each fmi2FreeInstance, as fmpy does; loading it again finds them. pythonfmu gets the proxy's own memory callbacks
 * (calloc and free), never the host's, because a recycled instance outlives the host
 * instance it was made for. An instance whose reset fails is not recycled (it is leaked, as
 * after a failed initialisation).
 *
 * Logging. pythonfmu drops every message, fmi2Error ones included, unless debug logging is on
 * (loggingOn of fmi2Instantiate, fmi2SetDebugLogging). So that the proxy sees the error (and
 * the host gets it) whatever the host chose, pythonfmu always runs with debug logging on and
 * all categories, and the proxy applies the host's settings with pythonfmu's rule (loggingOn,
 * and the category in the list, if one was given), except that fmi2Error and fmi2Fatal
 * messages always reach the host's logger: FMI 2.0's loggingOn is about debug messages.
 *
 * A load failure is reported through the logger of fmi2Instantiate (which then returns NULL).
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
#define fmi2True 1
#define fmi2False 0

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
/* fmi2SetDebugLogging is forwarded by a function of its own (see "Logging" above). */
#define PROXY_SPECIAL_FUNCTIONS(X)                                                                                  \
    X(fmi2SetDebugLogging, (fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]), (c, on, n, cat))
/* Forwarded as they are. */
#define PROXY_STATUS_FUNCTIONS(X)                                                                                   \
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
    PROXY_SPECIAL_FUNCTIONS(DECLARE_POINTER)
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

/* pythonfmu 0.7's exported finalizePythonInterpreter(), or NULL (see at_exit). */
static void (*backend_finalize)(void);

/* At process exit pythonfmu's binary is still loaded (it is never unloaded, see "Recycled
 * instances"), and pythonfmu 0.7 then releases its global std::shared_ptr<PyState> twice:
 * once in the C++ static destructors (run by exit()) and once more, on the destroyed object,
 * in its __attribute__((destructor)) (run later by _dl_fini), writing into freed memory.
 * That aborted about one process in twenty ("corrupted double-linked list"). Registered
 * right after pythonfmu's binary is loaded, this handler runs before those static
 * destructors (exit handlers run in reverse order) and empties the pointer the way
 * pythonfmu's own destructor would; both later releases then find it empty. */
static void at_exit(void)
{
    if (backend_finalize != NULL) backend_finalize();
}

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
    PROXY_SPECIAL_FUNCTIONS(RESOLVE)
    PROXY_STATUS_FUNCTIONS(RESOLVE)
    *(void **)(&backend_finalize) = dlsym(handle, "finalizePythonInterpreter"); /* optional */
    if (backend_finalize != NULL) atexit(at_exit);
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

/* --- instances ---------------------------------------------------------------------------- */

#define PROXY_MAGIC 0x50464d55u /* "PFMU": a ProxyInstance that has not been freed */

/* Which forwarded call an instance is in (CALL_fmi2DoStep, ...). */
#define DECLARE_CALL(name, params, args) CALL_##name,
enum { CALL_NONE, PROXY_SPECIAL_FUNCTIONS(DECLARE_CALL) PROXY_STATUS_FUNCTIONS(DECLARE_CALL) };

typedef struct {
    unsigned magic;
    fmi2Component backend;           /* pythonfmu's instance */
    fmi2CallbackFunctions callbacks; /* given to pythonfmu, which keeps a pointer to it */
    fmi2CallbackLogger host_logger;
    fmi2StepFinished host_step_finished;
    fmi2ComponentEnvironment host_env;
    char *name;        /* the instance name, for the proxy's own messages */
    int debug_logging; /* the host's loggingOn (fmi2Instantiate, fmi2SetDebugLogging) */
    size_t ncategories; /* and its categories (none: all) */
    char **categories;
    int call;         /* CALL_... while a forwarded call runs, else CALL_NONE */
    int error_logged; /* an fmi2Error message was logged during the current call */
    int failed_init;  /* the instance failed initialisation: only fmi2FreeInstance is left */
    int freed;        /* fmi2FreeInstance was called: leaked (failed) or pooled (recycled) */
    char *resources;  /* fmuResourceLocation of the first fmi2Instantiate (the pool's key) */
    int visible;      /* and its visible flag */
    void *next_pooled;
} ProxyInstance;

/* Records whose pythonfmu instance was reset by fmi2FreeInstance, ready for fmi2Instantiate. */
static pthread_mutex_t pool_lock = PTHREAD_MUTEX_INITIALIZER;
static ProxyInstance *pool;

static void *proxy_calloc(size_t n, size_t size) { return calloc(n, size); }

static void proxy_free(void *p) { free(p); }

/* A pooled record for this resource location and visible flag, taken out of the pool, or NULL. */
static ProxyInstance *take_pooled(fmi2String resources, int visible)
{
    pthread_mutex_lock(&pool_lock);
    ProxyInstance **link = &pool;
    while (*link != NULL && !(strcmp((*link)->resources, resources) == 0 && (*link)->visible == visible))
        link = (ProxyInstance **)&(*link)->next_pooled;
    ProxyInstance *found = *link;
    if (found != NULL) *link = found->next_pooled;
    pthread_mutex_unlock(&pool_lock);
    return found;
}

static void put_pooled(ProxyInstance *self)
{
    pthread_mutex_lock(&pool_lock);
    self->next_pooled = pool;
    pool = self;
    pthread_mutex_unlock(&pool_lock);
}

static void free_categories(char **categories, size_t n)
{
    for (size_t i = 0; i < n; ++i) free(categories[i]);
    free(categories);
}

/* Whether the host asked for messages of this category: pythonfmu's own rule (debug logging
 * on, and no category list or the category in it; a missing category is ""). */
static int category_wanted(const ProxyInstance *self, fmi2String category)
{
    if (!self->debug_logging) return 0;
    if (self->ncategories == 0) return 1;
    for (size_t i = 0; i < self->ncategories; ++i)
        if (strcmp(self->categories[i], category != NULL ? category : "") == 0) return 1;
    return 0;
}

static int is_init_call(int call)
{
    return call == CALL_fmi2SetupExperiment || call == CALL_fmi2EnterInitializationMode ||
           call == CALL_fmi2ExitInitializationMode;
}

/* A message of the proxy itself to the host's logger. */
static void proxy_log(const ProxyInstance *self, fmi2Status status, const char *category, const char *fmt, ...)
{
    if (self->host_logger == NULL) return;
    char text[1024];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt, ap);
    va_end(ap);
    self->host_logger(self->host_env, self->name, status, category, "%s", text);
}

/* The logger pythonfmu calls: note the status, format the message, pass it on to the host. */
static void proxy_logger(fmi2ComponentEnvironment env, fmi2String instanceName, fmi2Status status,
                         fmi2String category, fmi2String message, ...)
{
    ProxyInstance *self = env;
    if (self == NULL || self->freed) return; /* a leaked instance: the host's environment may be gone */
    if (is_init_call(self->call)) {
        if (status == fmi2Error)
            self->error_logged = 1;
        else if (status == fmi2Fatal && self->error_logged)
            status = fmi2Error; /* pythonfmu's report of the exception raised after that error */
    }
    if (self->host_logger == NULL || message == NULL) return;
    if (status < fmi2Error && !category_wanted(self, category)) return; /* errors always reach the host */
    char small[2048];
    char *text = small;
    va_list ap;
    va_start(ap, message);
    int n = vsnprintf(small, sizeof small, message, ap);
    va_end(ap);
    if (n < 0) {
        text = (char *)message; /* not a valid format: pass the text on as it is */
    } else if ((size_t)n >= sizeof small) {
        char *big = malloc((size_t)n + 1);
        if (big != NULL) {
            va_start(ap, message);
            vsnprintf(big, (size_t)n + 1, message, ap);
            va_end(ap);
            text = big;
        } /* else: the truncated text */
    }
    (void)instanceName; /* pythonfmu's: the first name of a recycled instance */
    self->host_logger(self->host_env, self->name, status, category, "%s", text);
    if (text != small && text != message) free(text);
}

static void proxy_step_finished(fmi2ComponentEnvironment env, fmi2Status status)
{
    ProxyInstance *self = env;
    if (self != NULL && !self->freed && self->host_step_finished != NULL)
        self->host_step_finished(self->host_env, status);
}

/* The instance behind c at the start of a forwarded call, or NULL (the call returns fmi2Error). */
static ProxyInstance *begin_call(fmi2Component c, int call, const char *name)
{
    ProxyInstance *self = c;
    if (self == NULL || self->magic != PROXY_MAGIC) return NULL;
    if (self->failed_init) {
        if (call == CALL_fmi2Reset)
            proxy_log(self, fmi2Error, "logStatusError",
                      "%s: fmi2Reset is not possible: the initialisation of this instance failed (see the error "
                      "logged by fmi2ExitInitializationMode) and pythonfmu cannot reset it; free it with "
                      "fmi2FreeInstance and instantiate a new one",
                      self->name);
        else
            proxy_log(self, fmi2Error, "logStatusError",
                      "%s: %s refused: the initialisation of this instance failed (see the error logged by "
                      "fmi2ExitInitializationMode); only fmi2FreeInstance is possible",
                      self->name, name);
        return NULL;
    }
    self->call = call;
    self->error_logged = 0;
    return self;
}

static fmi2Status end_call(ProxyInstance *self, int call, const char *name, fmi2Status status)
{
    if (is_init_call(call) && status == fmi2Fatal && self->error_logged) {
        self->failed_init = 1;
        status = fmi2Error;
        proxy_log(self, fmi2Error, "logStatusError",
                  "%s: %s failed (see the error above); the instance can only be freed (fmi2FreeInstance)",
                  self->name, name);
    }
    self->call = CALL_NONE;
    return status;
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
    const char *resources = fmuResourceLocation != NULL ? fmuResourceLocation : "";
    ProxyInstance *self = fmuType == fmi2CoSimulation ? take_pooled(resources, visible != fmi2False) : NULL;
    int recycled = self != NULL;
    if (!recycled) self = calloc(1, sizeof *self);
    char *name = strdup(instanceName ? instanceName : "");
    char *resources_copy = recycled ? self->resources : strdup(resources);
    if (self == NULL || name == NULL || resources_copy == NULL) {
        if (recycled)
            put_pooled(self);
        else {
            free(self);
            free(resources_copy);
        }
        free(name);
        if (functions != NULL && functions->logger != NULL)
            functions->logger(functions->componentEnvironment, instanceName ? instanceName : "", fmi2Error,
                              "logStatusError", "%s", "fmi2Instantiate: out of memory");
        return NULL;
    }
    self->name = name;
    self->resources = resources_copy;
    self->visible = visible != fmi2False;
    self->debug_logging = loggingOn != fmi2False;
    self->host_logger = functions != NULL ? functions->logger : NULL;
    self->host_step_finished = functions != NULL ? functions->stepFinished : NULL;
    self->host_env = functions != NULL ? functions->componentEnvironment : NULL;
    self->call = CALL_NONE;
    self->error_logged = 0;
    self->next_pooled = NULL;
    self->freed = 0;
    self->magic = PROXY_MAGIC;
    if (recycled) return self; /* reset by fmi2FreeInstance: a fresh pythonfmu instance */
    /* The proxy's logger and memory callbacks, with this record as componentEnvironment
     * (the members are const: initialise a copy and move it in). */
    const fmi2CallbackFunctions callbacks = {proxy_logger, proxy_calloc, proxy_free, proxy_step_finished, self};
    memcpy(&self->callbacks, &callbacks, sizeof callbacks);
    /* pythonfmu logs everything to the proxy, which applies the host's logging settings */
    self->backend = backend.fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, &self->callbacks,
                                            visible, fmi2True);
    if (self->backend == NULL) {
        self->magic = 0;
        free(self->name);
        free(self->resources);
        free(self);
        return NULL;
    }
    return self;
}

EXPORT void fmi2FreeInstance(fmi2Component c)
{
    ProxyInstance *self = c;
    if (self == NULL || self->magic != PROXY_MAGIC || backend.fmi2FreeInstance == NULL) return;
    if (self->failed_init) {
        /* pythonfmu's fmi2FreeInstance would crash after the fatal of the failed initialisation:
         * leak its instance, and this record (pythonfmu keeps a pointer to self->callbacks). */
        self->freed = 1;
        self->magic = 0;
        return;
    }
    /* Recycle (see "Recycled instances" above): the host's callbacks are dropped first, so that
     * nothing the reset logs reaches a host that has let go of this instance. */
    self->magic = 0;
    self->freed = 1;
    self->host_logger = NULL;
    self->host_step_finished = NULL;
    self->host_env = NULL;
    free_categories(self->categories, self->ncategories);
    self->categories = NULL;
    self->ncategories = 0;
    free(self->name);
    self->name = NULL;
    if (backend.fmi2Reset(self->backend) == fmi2OK) put_pooled(self);
    /* else: leaked, like a failed initialisation (pythonfmu's free is unsafe after a fatal) */
}

/* The host's settings stay with the proxy; pythonfmu keeps logging everything to it. */
EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                                      const fmi2String categories[])
{
    if (backend.fmi2SetDebugLogging == NULL) return fmi2Error;
    ProxyInstance *self = begin_call(c, CALL_fmi2SetDebugLogging, "fmi2SetDebugLogging");
    if (self == NULL) return fmi2Error;
    size_t n = loggingOn != fmi2False && categories != NULL ? nCategories : 0;
    char **copy = n > 0 ? calloc(n, sizeof *copy) : NULL;
    int ok = n == 0 || copy != NULL;
    for (size_t i = 0; ok && i < n; ++i) ok = (copy[i] = strdup(categories[i] != NULL ? categories[i] : "")) != NULL;
    if (!ok) {
        free_categories(copy, copy != NULL ? n : 0);
        proxy_log(self, fmi2Error, "logStatusError", "%s: fmi2SetDebugLogging: out of memory", self->name);
        return end_call(self, CALL_fmi2SetDebugLogging, "fmi2SetDebugLogging", fmi2Error);
    }
    free_categories(self->categories, self->ncategories);
    self->categories = copy;
    self->ncategories = n;
    self->debug_logging = loggingOn != fmi2False;
    return end_call(self, CALL_fmi2SetDebugLogging, "fmi2SetDebugLogging",
                    backend.fmi2SetDebugLogging(self->backend, fmi2True, 0, NULL));
}

/* Every other function: forwarded to pythonfmu with its instance in place of the proxy's
 * (c is reassigned, so that the argument list names pythonfmu's instance). */
#define DEFINE_WRAPPER(name, params, args)                                       \
    EXPORT fmi2Status name params                                                \
    {                                                                            \
        if (backend.name == NULL) return fmi2Error;                              \
        ProxyInstance *self = begin_call(c, CALL_##name, #name);                 \
        if (self == NULL) return fmi2Error;                                      \
        c = self->backend;                                                       \
        return end_call(self, CALL_##name, #name, backend.name args);            \
    }

PROXY_STATUS_FUNCTIONS(DEFINE_WRAPPER)

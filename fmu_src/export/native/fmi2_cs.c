/*
 * fmi2_cs.c - a generic FMI 2.0 co-simulation wrapper for one model (see fmi2_model.h).
 *
 * Every fmi2 function is here and honest:
 *   - fmi2Instantiate checks the type (co-simulation only) and the GUID against the generated
 *     fmu_guid.h; each instance owns all its data (no global mutable state), so any number of
 *     instances live in one process;
 *   - the FMI 2.0 co-simulation state machine (section 4.2.4): a call in the wrong state
 *     returns fmi2Error with a message and changes nothing; so does a bad value reference, a
 *     wrong type, a set of an output or of a fixed parameter after initialisation;
 *   - parameter values are checked at fmi2ExitInitializationMode against the table's range,
 *     with the messages of fmu_src/fmi/variables.py (value_problems); a bad one is fmi2Error
 *     and the instance stays in the error state until fmi2Reset (or a restored FMU state);
 *   - fmi2DoStep refuses a communication point that does not follow on from the previous step
 *     (fmu_src/fmi/model_description.py time_refusal: the same tolerance and message);
 *   - FMU states: fmi2Get/Set/FreeFMUstate with handles checked against the instance's own
 *     list, and a serialised form with a format tag, a version, the model's GUID, the length,
 *     a CRC-32 and the values, checked whole (parameters in range, outputs and hidden values
 *     finite, the model's own checks) before anything is applied; bit-identical on replay;
 *   - nothing is fmi2Fatal unless the instance cannot go on (its memory is not an instance's
 *     any more); after fmi2Fatal every call but fmi2FreeInstance is refused;
 *   - messages go to the host's logger with a declared category, as the message itself with
 *     every '%' doubled (never the model's text as a format with arguments); fmi2Error and
 *     fmi2Fatal messages always get through, the others as loggingOn and the categories say.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2_model.h"
#include "pyrepr.h"
#include "fmu_guid.h" /* MODEL_GUID */

#if defined(_WIN32)
#define EXPORT __declspec(dllexport)
#elif defined(__GNUC__)
#define EXPORT __attribute__((visibility("default")))
#else
#define EXPORT
#endif

#include "fmi2_types.h"

typedef const fmi2ValueReference VR;


/* --- the instance ------------------------------------------------------------------------- */

#define INSTANCE_MAGIC 0x464d4932u /* "FMI2" */
#define STATE_MAGIC 0x53544154u    /* "STAT" */

enum {
    PHASE_INSTANTIATED = 1,
    PHASE_INIT = 2,
    PHASE_STEP = 4,
    PHASE_TERMINATED = 8,
    PHASE_ERROR = 16,
    PHASE_FATAL = 32
};
#define ALL_BUT_FATAL (PHASE_INSTANTIATED | PHASE_INIT | PHASE_STEP | PHASE_TERMINATED | PHASE_ERROR)

typedef struct StateRecord {
    unsigned magic;
    struct StateRecord *next;
    int initialised;  /* the model was built: restoring gives stepComplete */
    int phase;        /* if not initialised: instantiated or initializationMode */
    double t_next, h_prev, last_time;
    ModelValues values;
    double hidden_r[MODEL_HIDDEN_REALS > 0 ? MODEL_HIDDEN_REALS : 1];
    uint64_t hidden_w[MODEL_HIDDEN_WORDS > 0 ? MODEL_HIDDEN_WORDS : 1];
} StateRecord;

typedef struct {
    unsigned magic;
    char *name;
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment env;
    int logging_on;
    unsigned categories; /* bit per declared category; 0: all */
    int phase;
    int failed_init;    /* the error state comes from a failed fmi2ExitInitializationMode */
    int initialised;    /* the model was built */
    double t_start;
    double t_next;      /* where the next fmi2DoStep must start, s */
    double h_prev;      /* the last step size, s (0 before the first) */
    double last_time;   /* end of the last successful step, s */
    ModelValues values;
    Model model;
    StateRecord *states; /* the FMU states this instance handed out */
    ModelLog log;
} Instance;

static const char *const category_names[] = {MODEL_LOG_CATEGORIES};
#define NCATEGORIES ((int)(sizeof category_names / sizeof category_names[0]))

static const char *status_category(int status)
{
    switch (status) {
    case fmi2OK: return "logStatusOk";
    case fmi2Warning: return "logStatusWarning";
    case fmi2Discard: return "logStatusDiscard";
    case fmi2Error: return "logStatusError";
    case fmi2Fatal: return "logStatusFatal";
    default: return "logAll";
    }
}

static int category_index(const char *name)
{
    for (int k = 0; k < NCATEGORIES; ++k)
        if (strcmp(name, category_names[k]) == 0) return k;
    return -1;
}

/* The text to the host's logger as the message itself, every '%' doubled. */
static void emit(const Instance *self, int status, const char *text)
{
    if (self->logger == NULL) return;
    const char *category = status_category(status);
    if (status < fmi2Error) { /* debug messages as the host asked; errors always */
        if (!self->logging_on) return;
        int k = category_index(category);
        if (self->categories != 0 && (k < 0 || !(self->categories & (1u << k)))) return;
    }
    size_t need = 1;
    for (const char *p = text; *p != '\0'; ++p) need += *p == '%' ? 2 : 1;
    char small[2048];
    char *out = need <= sizeof small ? small : malloc(need);
    size_t cap = need;
    if (out == NULL) {
        out = small;
        cap = sizeof small;
    }
    size_t k = 0;
    for (const char *p = text; *p != '\0' && k + (*p == '%' ? 2u : 1u) < cap; ++p) {
        if (*p == '%') out[k++] = '%';
        out[k++] = *p;
    }
    out[k] = '\0';
    self->logger(self->env, self->name, (fmi2Status)status, category, out);
    if (out != small) free(out);
}

static void vlog(const Instance *self, int status, const char *fmt, va_list ap)
{
    char text[2048];
    vsnprintf(text, sizeof text, fmt, ap);
    emit(self, status, text);
}

static void say(const Instance *self, int status, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 3, 4)))
#endif
    ;

static void say(const Instance *self, int status, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    vlog(self, status, fmt, ap);
    va_end(ap);
}

static void model_log_sink(void *context, int status, const char *text) { emit(context, status, text); }

void model_log(const ModelLog *log, int status, const char *fmt, ...)
{
    char text[2048];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt, ap);
    va_end(ap);
    log->log(log->context, status, text);
}

static const char *phase_name(int phase)
{
    switch (phase) {
    case PHASE_INSTANTIATED: return "instantiated";
    case PHASE_INIT: return "initializationMode";
    case PHASE_STEP: return "stepComplete";
    case PHASE_TERMINATED: return "terminated";
    case PHASE_ERROR: return "error";
    case PHASE_FATAL: return "fatal";
    default: return "?";
    }
}

static void phase_names(int mask, char *buf, size_t size)
{
    buf[0] = '\0';
    for (int p = PHASE_INSTANTIATED; p <= PHASE_FATAL; p <<= 1)
        if (mask & p) {
            size_t len = strlen(buf);
            snprintf(buf + len, size - len, "%s%s", len ? ", " : "", phase_name(p));
        }
}

/* The instance behind c if the call is allowed in its phase, else NULL (with a message). */
static Instance *begin(fmi2Component c, const char *fn, int allowed)
{
    Instance *self = c;
    if (self == NULL || self->magic != INSTANCE_MAGIC) return NULL;
    if (self->phase == PHASE_FATAL) {
        say(self, fmi2Error, "%s: %s refused: the instance had a fatal error; only fmi2FreeInstance is possible",
            self->name, fn);
        return NULL;
    }
    if (!(self->phase & allowed)) {
        char states[160];
        phase_names(allowed, states, sizeof states);
        if (self->phase == PHASE_ERROR && self->failed_init)
            say(self, fmi2Error,
                "%s: %s refused: the initialisation of this instance failed (see the error logged by "
                "fmi2ExitInitializationMode); fmi2Reset, fmi2SetFMUstate or fmi2FreeInstance are possible",
                self->name, fn);
        else
            say(self, fmi2Error, "%s: %s refused: not allowed in the FMI 2.0 state %s (allowed in: %s); nothing was done",
                self->name, fn, phase_name(self->phase), states);
        return NULL;
    }
    return self;
}

static void set_start_values(ModelValues *v)
{
    memset(v, 0, sizeof *v);
    for (int k = 0; k < MODEL_NVARS; ++k) {
        const ModelVariable *var = &model_variables[k];
        if (var->type == 'R') v->r[var->index] = var->start;
        else if (var->type == 'I') v->i[var->index] = (int)var->start;
        else v->b[var->index] = var->start != 0.0;
    }
}

/* --- parameter checks (fmu_src/fmi/variables.py: value_problem, shown_value) -------------- */

static void shown(const ModelVariable *var, double value, char *buf, size_t size)
{
    char r[32];
    if (var->type == 'I') {
        snprintf(buf, size, "%s = %d", var->name, (int)value);
    } else {
        int unit = var->unit[0] != '\0' && strcmp(var->unit, "1") != 0;
        snprintf(buf, size, "%s = %s%s%s", var->name, py_float_repr(value, r), unit ? " " : "", unit ? var->unit : "");
    }
}

/* What is wrong with a parameter value, or NULL; `problem` receives the message text. */
static const char *value_problem(const ModelVariable *var, double value, char *problem, size_t size)
{
    if (var->causality != 'p' || var->type == 'B') return NULL;
    char lo[32] = "-inf", hi[32] = "inf";
    if (var->has_min) snprintf(lo, sizeof lo, "%g", var->min);
    if (var->has_max) snprintf(hi, sizeof hi, "%g", var->max);
    char name[160];
    shown(var, value, name, sizeof name);
    if (!isfinite(value)) {
        snprintf(problem, size, "parameter %s: must be finite, allowed range [%s, %s]", name, lo, hi);
        return problem;
    }
    if ((var->has_min && value < var->min) || (var->has_max && value > var->max)) {
        snprintf(problem, size, "parameter %s: outside the allowed range [%s, %s]", name, lo, hi);
        return problem;
    }
    return NULL;
}

static double value_of(const ModelValues *v, const ModelVariable *var)
{
    if (var->type == 'R') return v->r[var->index];
    if (var->type == 'I') return v->i[var->index];
    return v->b[var->index];
}

/* Log every bad parameter of `v` (when self is not NULL); the number found. A first problem
 * goes to `first` if given. */
static int parameter_problems(const Instance *self, const ModelValues *v, char *first, size_t size)
{
    int n = 0;
    char text[400];
    for (int k = 0; k < MODEL_NVARS; ++k) {
        const ModelVariable *var = &model_variables[k];
        if (value_problem(var, value_of(v, var), text, sizeof text) == NULL) continue;
        if (self != NULL) say(self, fmi2Error, "%s", text);
        if (n == 0 && first != NULL) snprintf(first, size, "%s", text);
        ++n;
    }
    return n;
}

/* --- life cycle --------------------------------------------------------------------------- */

EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }
EXPORT const char *fmi2GetVersion(void) { return "2.0"; }

static void reset_instance(Instance *self)
{
    self->phase = PHASE_INSTANTIATED;
    self->failed_init = 0;
    self->initialised = 0;
    self->t_start = self->t_next = self->h_prev = self->last_time = 0.0;
    set_start_values(&self->values);
    memset(&self->model, 0, sizeof self->model);
}

EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                     fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                                     fmi2Boolean visible, fmi2Boolean loggingOn)
{
    (void)fmuResourceLocation, (void)visible; /* the model needs no resources */
    if (functions == NULL) return NULL;
    Instance probe = {0};
    probe.logger = functions->logger;
    probe.env = functions->componentEnvironment;
    probe.name = (char *)(instanceName != NULL ? instanceName : "");
    if (instanceName == NULL || instanceName[0] == '\0') {
        say(&probe, fmi2Error, "fmi2Instantiate: the instance name is empty; FMI 2.0 requires one");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        say(&probe, fmi2Error, "%s: fmi2Instantiate: fmuType %d: %s is a co-simulation FMU only (fmi2CoSimulation = 1)",
            instanceName, (int)fmuType, MODEL_IDENTIFIER);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, MODEL_GUID) != 0) {
        say(&probe, fmi2Error,
            "%s: fmi2Instantiate: GUID %s does not match this binary's %s: the modelDescription.xml is of "
            "another build of %s",
            instanceName, fmuGUID != NULL ? fmuGUID : "(NULL)", MODEL_GUID, MODEL_IDENTIFIER);
        return NULL;
    }
    Instance *self = calloc(1, sizeof *self);
    char *name = malloc(strlen(instanceName) + 1);
    if (self == NULL || name == NULL) {
        free(self);
        free(name);
        say(&probe, fmi2Error, "%s: fmi2Instantiate: out of memory", instanceName);
        return NULL;
    }
    strcpy(name, instanceName);
    self->magic = INSTANCE_MAGIC;
    self->name = name;
    self->logger = functions->logger;
    self->env = functions->componentEnvironment;
    self->logging_on = loggingOn != fmi2False;
    self->log.log = model_log_sink;
    self->log.context = self;
    reset_instance(self);
    return self;
}

static void drop_states(Instance *self)
{
    while (self->states != NULL) {
        StateRecord *r = self->states;
        self->states = r->next;
        r->magic = 0;
        free(r);
    }
}

EXPORT void fmi2FreeInstance(fmi2Component c)
{
    Instance *self = c;
    if (self == NULL || self->magic != INSTANCE_MAGIC) return;
    drop_states(self);
    self->magic = 0;
    free(self->name);
    free(self);
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                                      const fmi2String categories[])
{
    Instance *self = begin(c, "fmi2SetDebugLogging", ALL_BUT_FATAL);
    if (self == NULL) return fmi2Error;
    unsigned mask = 0;
    if (nCategories > 0 && categories == NULL) {
        say(self, fmi2Error, "%s: fmi2SetDebugLogging: categories is NULL with nCategories = %zu; nothing was done",
            self->name, nCategories);
        return fmi2Error;
    }
    for (size_t k = 0; k < nCategories; ++k) {
        int i = categories[k] != NULL ? category_index(categories[k]) : -1;
        if (i < 0) {
            say(self, fmi2Error,
                "%s: fmi2SetDebugLogging: category %s is not declared by %s (declared: %s); nothing was done",
                self->name, categories[k] != NULL ? categories[k] : "(NULL)", MODEL_IDENTIFIER, MODEL_LOG_CATEGORY_LIST);
            return fmi2Error;
        }
        mask |= 1u << i;
    }
    self->logging_on = loggingOn != fmi2False;
    self->categories = mask;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                                      fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    (void)toleranceDefined, (void)tolerance; /* a fixed-step model: no tolerance to honour */
    Instance *self = begin(c, "fmi2SetupExperiment", PHASE_INSTANTIATED);
    if (self == NULL) return fmi2Error;
    char a[32], b[32];
    if (!isfinite(startTime)) {
        say(self, fmi2Error, "%s: fmi2SetupExperiment: startTime = %s s must be finite; nothing was done", self->name,
            py_float_repr(startTime, a));
        return fmi2Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        say(self, fmi2Error, "%s: fmi2SetupExperiment: stopTime = %s s is before startTime = %s s; nothing was done",
            self->name, py_float_repr(stopTime, a), py_float_repr(startTime, b));
        return fmi2Error;
    }
    self->t_start = self->t_next = self->last_time = startTime;
    return fmi2OK;
}

EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    Instance *self = begin(c, "fmi2EnterInitializationMode", PHASE_INSTANTIATED);
    if (self == NULL) return fmi2Error;
    self->phase = PHASE_INIT;
    return fmi2OK;
}

EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    Instance *self = begin(c, "fmi2ExitInitializationMode", PHASE_INIT);
    if (self == NULL) return fmi2Error;
    int bad = parameter_problems(self, &self->values, NULL, 0);
    if (bad == 0 && model_initialise(&self->model, &self->values, &self->log) == MODEL_OK) {
        self->initialised = 1;
        self->phase = PHASE_STEP;
        return fmi2OK;
    }
    self->phase = PHASE_ERROR;
    self->failed_init = 1;
    say(self, fmi2Error,
        "%s: fmi2ExitInitializationMode failed (see the error above); fmi2Reset, fmi2SetFMUstate or "
        "fmi2FreeInstance are possible",
        self->name);
    return fmi2Error;
}

EXPORT fmi2Status fmi2Terminate(fmi2Component c)
{
    Instance *self = begin(c, "fmi2Terminate", PHASE_STEP);
    if (self == NULL) return fmi2Error;
    self->phase = PHASE_TERMINATED;
    return fmi2OK;
}

EXPORT fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *self = begin(c, "fmi2Reset", ALL_BUT_FATAL);
    if (self == NULL) return fmi2Error;
    reset_instance(self);
    return fmi2OK;
}

/* --- get and set --------------------------------------------------------------------------- */

static const char *type_name(char type)
{
    switch (type) {
    case 'R': return "Real";
    case 'I': return "Integer";
    case 'B': return "Boolean";
    default: return "String";
    }
}

static const char *article(char type) { return type == 'I' ? "an" : "a"; }

/* 1 if every value reference is a variable of `type` that may be read (or set) now, else 0
 * with a message; nothing is read or written before all pass. */
static int check_vrs(const Instance *self, const char *fn, const fmi2ValueReference vr[], size_t n, const void *v,
                     char type, int set)
{
    if (n > 0 && (vr == NULL || v == NULL)) {
        say(self, fmi2Error, "%s: %s: %s is NULL with nvr = %zu; nothing was done", self->name, fn,
            vr == NULL ? "vr" : "value", n);
        return 0;
    }
    for (size_t k = 0; k < n; ++k) {
        if (vr[k] >= (fmi2ValueReference)MODEL_NVARS) {
            say(self, fmi2Error,
                "%s: %s: value reference %u (element %zu) is not a variable of %s (value references 0 to %d); "
                "nothing was done",
                self->name, fn, vr[k], k, MODEL_IDENTIFIER, MODEL_NVARS - 1);
            return 0;
        }
        const ModelVariable *var = &model_variables[vr[k]];
        if (var->type != type) {
            say(self, fmi2Error, "%s: %s: value reference %u is %s, %s %s, not %s %s: use fmi2%s%s; nothing was done",
                self->name, fn, vr[k], var->name, article(var->type), type_name(var->type), article(type),
                type_name(type), set ? "Set" : "Get", type_name(var->type));
            return 0;
        }
        if (!set) continue;
        if (var->causality == 'o') {
            say(self, fmi2Error, "%s: %s: value reference %u is %s, an output: it cannot be set; nothing was done",
                self->name, fn, vr[k], var->name);
            return 0;
        }
        if (self->phase == PHASE_STEP && var->causality == 'p' && var->variability != 't') {
            say(self, fmi2Error,
                "%s: %s: value reference %u is %s, a fixed parameter: it can only be set before "
                "fmi2ExitInitializationMode (after it, only inputs and tunable parameters); nothing was done",
                self->name, fn, vr[k], var->name);
            return 0;
        }
    }
    return 1;
}

#define M_GET (PHASE_INIT | PHASE_STEP | PHASE_TERMINATED | PHASE_ERROR)
#define M_SET (PHASE_INSTANTIATED | PHASE_INIT | PHASE_STEP)

EXPORT fmi2Status fmi2GetReal(fmi2Component c, VR vr[], size_t n, fmi2Real v[])
{
    Instance *self = begin(c, "fmi2GetReal", M_GET);
    if (self == NULL || !check_vrs(self, "fmi2GetReal", vr, n, v, 'R', 0)) return fmi2Error;
    for (size_t k = 0; k < n; ++k) v[k] = self->values.r[model_variables[vr[k]].index];
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetInteger(fmi2Component c, VR vr[], size_t n, fmi2Integer v[])
{
    Instance *self = begin(c, "fmi2GetInteger", M_GET);
    if (self == NULL || !check_vrs(self, "fmi2GetInteger", vr, n, v, 'I', 0)) return fmi2Error;
    for (size_t k = 0; k < n; ++k) v[k] = self->values.i[model_variables[vr[k]].index];
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetBoolean(fmi2Component c, VR vr[], size_t n, fmi2Boolean v[])
{
    Instance *self = begin(c, "fmi2GetBoolean", M_GET);
    if (self == NULL || !check_vrs(self, "fmi2GetBoolean", vr, n, v, 'B', 0)) return fmi2Error;
    for (size_t k = 0; k < n; ++k) v[k] = self->values.b[model_variables[vr[k]].index];
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetString(fmi2Component c, VR vr[], size_t n, fmi2String v[])
{
    Instance *self = begin(c, "fmi2GetString", M_GET);
    if (self == NULL || !check_vrs(self, "fmi2GetString", vr, n, v, 'S', 0)) return fmi2Error;
    return fmi2OK; /* no String variables: only n = 0 gets here */
}

EXPORT fmi2Status fmi2SetReal(fmi2Component c, VR vr[], size_t n, const fmi2Real v[])
{
    Instance *self = begin(c, "fmi2SetReal", M_SET);
    if (self == NULL || !check_vrs(self, "fmi2SetReal", vr, n, v, 'R', 1)) return fmi2Error;
    for (size_t k = 0; k < n; ++k) self->values.r[model_variables[vr[k]].index] = v[k];
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetInteger(fmi2Component c, VR vr[], size_t n, const fmi2Integer v[])
{
    Instance *self = begin(c, "fmi2SetInteger", M_SET);
    if (self == NULL || !check_vrs(self, "fmi2SetInteger", vr, n, v, 'I', 1)) return fmi2Error;
    for (size_t k = 0; k < n; ++k) self->values.i[model_variables[vr[k]].index] = v[k];
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetBoolean(fmi2Component c, VR vr[], size_t n, const fmi2Boolean v[])
{
    Instance *self = begin(c, "fmi2SetBoolean", M_SET);
    if (self == NULL || !check_vrs(self, "fmi2SetBoolean", vr, n, v, 'B', 1)) return fmi2Error;
    for (size_t k = 0; k < n; ++k) self->values.b[model_variables[vr[k]].index] = v[k] != fmi2False;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetString(fmi2Component c, VR vr[], size_t n, const fmi2String v[])
{
    Instance *self = begin(c, "fmi2SetString", M_SET);
    if (self == NULL || !check_vrs(self, "fmi2SetString", vr, n, v, 'S', 1)) return fmi2Error;
    return fmi2OK;
}

/* --- stepping ------------------------------------------------------------------------------- */

/* fmu_src/fmi/model_description.py TIME_TOLERANCE and time_refusal. */
#define TIME_TOLERANCE 1e-6

EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    (void)noSetFMUStatePriorToCurrentPoint;
    Instance *self = begin(c, "fmi2DoStep", PHASE_STEP);
    if (self == NULL) return fmi2Error;
    char a[32], b[32], d[32];
    if (!(isfinite(h) && h >= 0.0)) {
        say(self, fmi2Error, "%s: do_step at t = %s s: step size %s s must be finite and >= 0", self->name,
            py_float_repr(t, a), py_float_repr(h, b));
        self->phase = PHASE_ERROR;
        return fmi2Error;
    }
    double scale = fmax(fmax(self->h_prev, fabs(self->t_next) * 1e-3), 1e-6);
    if (!(fabs(t - self->t_next) <= TIME_TOLERANCE * scale)) {
        say(self, fmi2Error,
            "%s: fmi2DoStep(currentCommunicationPoint = %s s, h = %s s) refused: the communication point must be "
            "where the previous step ended, t = %s s (or the start time after initialisation; a restored FMU state "
            "brings its own time); %s",
            self->name, py_float_repr(t, a), py_float_repr(h, b), py_float_repr(self->t_next, d),
            t < self->t_next ? "it goes back in time" : "it skips ahead");
        self->phase = PHASE_ERROR;
        return fmi2Error;
    }
    int st = model_step(&self->model, &self->values, t, h, &self->log);
    if (st == MODEL_FATAL) { /* the model says its memory is no longer an instance's: nothing can go on */
        self->phase = PHASE_FATAL;
        say(self, fmi2Fatal, "%s: fmi2DoStep: fatal error of the model (see above); only fmi2FreeInstance is possible",
            self->name);
        return fmi2Fatal;
    }
    if (st >= MODEL_ERROR) {
        self->phase = PHASE_ERROR;
        return fmi2Error;
    }
    self->t_next = t + h;
    self->h_prev = h;
    self->last_time = t + h;
    return st == MODEL_WARNING ? fmi2Warning : fmi2OK;
}

#define NOT_PROVIDED(fn, why)                                                                                   \
    do {                                                                                                        \
        Instance *self = begin(c, #fn, ALL_BUT_FATAL);                                                          \
        if (self == NULL) return fmi2Error;                                                                     \
        say(self, fmi2Error, "%s: %s is not provided by this FMU (%s); nothing was done", self->name, #fn, why); \
        return fmi2Error;                                                                                       \
    } while (0)

EXPORT fmi2Status fmi2CancelStep(fmi2Component c)
{
    NOT_PROVIDED(fmi2CancelStep, "canRunAsynchronuously=\"false\": no step is ever in progress");
}

EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, VR u[], size_t nu, VR z[], size_t nz,
                                               const fmi2Real dv[], fmi2Real dz[])
{
    (void)u, (void)nu, (void)z, (void)nz, (void)dv, (void)dz;
    NOT_PROVIDED(fmi2GetDirectionalDerivative, "providesDirectionalDerivative=\"false\"");
}

EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, VR vr[], size_t n, const fmi2Integer order[],
                                              const fmi2Real v[])
{
    (void)vr, (void)n, (void)order, (void)v;
    NOT_PROVIDED(fmi2SetRealInputDerivatives, "canInterpolateInputs=\"false\"");
}

EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, VR vr[], size_t n, const fmi2Integer order[],
                                               fmi2Real v[])
{
    (void)vr, (void)n, (void)order, (void)v;
    NOT_PROVIDED(fmi2GetRealOutputDerivatives, "maxOutputDerivativeOrder=\"0\"");
}

#define M_STATUS (PHASE_STEP | PHASE_TERMINATED | PHASE_ERROR)

#define STATUS_BEGIN(fn)                                                                 \
    Instance *self = begin(c, #fn, M_STATUS);                                            \
    if (self == NULL) return fmi2Error;                                                  \
    if (v == NULL) {                                                                     \
        say(self, fmi2Error, "%s: %s: value is NULL; nothing was done", self->name, #fn); \
        return fmi2Error;                                                                \
    }

EXPORT fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v)
{
    STATUS_BEGIN(fmi2GetStatus)
    say(self, fmi2Discard, "%s: fmi2GetStatus(kind %d): no status of this kind (this FMU never returns fmi2Pending)",
        self->name, (int)k);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v)
{
    STATUS_BEGIN(fmi2GetRealStatus)
    if (k == fmi2LastSuccessfulTime) {
        *v = self->last_time;
        return fmi2OK;
    }
    say(self, fmi2Discard, "%s: fmi2GetRealStatus(kind %d): only fmi2LastSuccessfulTime", self->name, (int)k);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v)
{
    STATUS_BEGIN(fmi2GetIntegerStatus)
    say(self, fmi2Discard, "%s: fmi2GetIntegerStatus(kind %d): no integer status", self->name, (int)k);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v)
{
    STATUS_BEGIN(fmi2GetBooleanStatus)
    if (k == fmi2Terminated) {
        *v = self->phase == PHASE_TERMINATED;
        return fmi2OK;
    }
    say(self, fmi2Discard, "%s: fmi2GetBooleanStatus(kind %d): only fmi2Terminated", self->name, (int)k);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v)
{
    STATUS_BEGIN(fmi2GetStringStatus)
    say(self, fmi2Discard, "%s: fmi2GetStringStatus(kind %d): no string status", self->name, (int)k);
    return fmi2Discard;
}

/* --- FMU states ----------------------------------------------------------------------------- */

static StateRecord *own_state(const Instance *self, const void *handle)
{
    for (StateRecord *r = self->states; r != NULL; r = r->next)
        if ((const void *)r == handle && r->magic == STATE_MAGIC) return r;
    return NULL;
}

static void snapshot(const Instance *self, StateRecord *r)
{
    r->initialised = self->initialised;
    r->phase = self->initialised ? PHASE_STEP : (self->phase == PHASE_INIT ? PHASE_INIT : PHASE_INSTANTIATED);
    r->t_next = self->t_next;
    r->h_prev = self->h_prev;
    r->last_time = self->last_time;
    r->values = self->values;
    memset(r->hidden_r, 0, sizeof r->hidden_r);
    memset(r->hidden_w, 0, sizeof r->hidden_w);
    if (self->initialised) model_get_hidden(&self->model, r->hidden_r, r->hidden_w);
}

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    Instance *self = begin(c, "fmi2GetFMUstate", ALL_BUT_FATAL);
    if (self == NULL) return fmi2Error;
    if (state == NULL) {
        say(self, fmi2Error, "%s: fmi2GetFMUstate: FMUstate is NULL; nothing was done", self->name);
        return fmi2Error;
    }
    StateRecord *r = *state == NULL ? NULL : own_state(self, *state);
    if (*state != NULL && r == NULL) {
        say(self, fmi2Error,
            "%s: fmi2GetFMUstate: *FMUstate = %p is not a state of this instance (pass NULL for a new one); nothing "
            "was done",
            self->name, *state);
        return fmi2Error;
    }
    if (r == NULL) {
        r = calloc(1, sizeof *r);
        if (r == NULL) {
            say(self, fmi2Error, "%s: fmi2GetFMUstate: out of memory; nothing was done", self->name);
            return fmi2Error;
        }
        r->magic = STATE_MAGIC;
        r->next = self->states;
        self->states = r;
    }
    snapshot(self, r);
    *state = r;
    return fmi2OK;
}

/* What is wrong with a state record for this model, or NULL; `built` receives the model. */
static const char *record_problem(const StateRecord *r, Model *built, char *why, size_t size)
{
    char first[400];
    if (parameter_problems(NULL, &r->values, first, sizeof first) > 0) {
        snprintf(why, size, "%s", first);
        return why;
    }
    if (!(isfinite(r->t_next) && isfinite(r->h_prev) && r->h_prev >= 0.0 && isfinite(r->last_time))) {
        snprintf(why, size, "the times of the state are not finite");
        return why;
    }
    for (int k = 0; k < MODEL_NB; ++k)
        if (r->values.b[k] != 0 && r->values.b[k] != 1) {
            snprintf(why, size, "a Boolean value is %d, not 0 or 1", r->values.b[k]);
            return why;
        }
    if (!r->initialised) return NULL;
    for (int k = 0; k < MODEL_NVARS; ++k) {
        const ModelVariable *var = &model_variables[k];
        if (var->causality == 'o' && var->type == 'R' && !isfinite(r->values.r[var->index])) {
            snprintf(why, size, "output %s is not finite", var->name);
            return why;
        }
    }
    for (int k = 0; k < MODEL_HIDDEN_REALS; ++k)
        if (!isfinite(r->hidden_r[k])) {
            snprintf(why, size, "hidden value %d is not finite", k);
            return why;
        }
    if (model_set_hidden(built, &r->values, r->hidden_r, r->hidden_w, why, size) != MODEL_OK) return why;
    return NULL;
}

EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state)
{
    Instance *self = begin(c, "fmi2SetFMUstate", ALL_BUT_FATAL);
    if (self == NULL) return fmi2Error;
    StateRecord *r = own_state(self, state);
    if (r == NULL) {
        say(self, fmi2Error,
            "%s: fmi2SetFMUstate: %p is not a live state of this instance (from fmi2GetFMUstate or "
            "fmi2DeSerializeFMUstate, not freed); nothing changed",
            self->name, state);
        return fmi2Error;
    }
    /* The model is large (the controller's is about 1.3 MB): built on the heap, not the stack. */
    Model *built = calloc(1, sizeof *built);
    char why[400];
    if (built == NULL) {
        say(self, fmi2Error, "%s: fmi2SetFMUstate: out of memory; nothing changed", self->name);
        return fmi2Error;
    }
    if (record_problem(r, built, why, sizeof why) != NULL) {
        say(self, fmi2Error, "%s: fmi2SetFMUstate: invalid %s state: %s; nothing changed", self->name, MODEL_IDENTIFIER,
            why);
        free(built);
        return fmi2Error;
    }
    self->values = r->values;
    self->t_next = r->t_next;
    self->h_prev = r->h_prev;
    self->last_time = r->last_time;
    self->initialised = r->initialised;
    self->failed_init = 0;
    self->phase = r->phase;
    if (r->initialised) self->model = *built;
    else memset(&self->model, 0, sizeof self->model);
    free(built);
    return fmi2OK;
}

EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    Instance *self = begin(c, "fmi2FreeFMUstate", ALL_BUT_FATAL);
    if (self == NULL) return fmi2Error;
    if (state == NULL || *state == NULL) return fmi2OK; /* nothing to free */
    StateRecord **link = &self->states;
    while (*link != NULL && (void *)*link != *state) link = &(*link)->next;
    if (*link == NULL) {
        say(self, fmi2Error, "%s: fmi2FreeFMUstate: %p is not a live state of this instance; nothing was done",
            self->name, *state);
        return fmi2Error;
    }
    StateRecord *r = *link;
    *link = r->next;
    r->magic = 0;
    free(r);
    *state = NULL;
    return fmi2OK;
}

/* Serialised form, little-endian: "UAVFMUNS", u32 version, u32 phase (0 instantiated,
 * 1 initializationMode, 2 initialised), the GUID (40 bytes, NUL-padded), u64 payload length,
 * u32 CRC-32 of the payload; the payload: t_next, h_prev, last_time, the Real values, the
 * Integer values (i32), the Boolean values (u8), the hidden reals, the hidden words (u64). */
#define SER_MAGIC "UAVFMUNS"
#define SER_VERSION 1u
#define SER_GUID 40
#define SER_HEADER (8 + 4 + 4 + SER_GUID + 8 + 4)
#define SER_PAYLOAD \
    ((size_t)(3 + MODEL_NR + MODEL_HIDDEN_REALS) * 8 + (size_t)MODEL_NI * 4 + (size_t)MODEL_NB + (size_t)MODEL_HIDDEN_WORDS * 8)

static uint32_t crc32_of(const unsigned char *p, size_t n)
{
    uint32_t crc = 0xFFFFFFFFu;
    for (size_t k = 0; k < n; ++k) {
        crc ^= p[k];
        for (int b = 0; b < 8; ++b) crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
    }
    return crc ^ 0xFFFFFFFFu;
}

static unsigned char *put_u(unsigned char *p, uint64_t x, int bytes)
{
    for (int k = 0; k < bytes; ++k) *p++ = (unsigned char)(x >> (8 * k));
    return p;
}

static uint64_t get_u(const unsigned char **p, int bytes)
{
    uint64_t x = 0;
    for (int k = 0; k < bytes; ++k) x |= (uint64_t)(*p)[k] << (8 * k);
    *p += bytes;
    return x;
}

static unsigned char *put_f(unsigned char *p, double x)
{
    uint64_t u;
    memcpy(&u, &x, 8);
    return put_u(p, u, 8);
}

static double get_f(const unsigned char **p)
{
    uint64_t u = get_u(p, 8);
    double x;
    memcpy(&x, &u, 8);
    return x;
}

EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate state, size_t *size)
{
    Instance *self = begin(c, "fmi2SerializedFMUstateSize", ALL_BUT_FATAL);
    if (self == NULL) return fmi2Error;
    if (own_state(self, state) == NULL || size == NULL) {
        say(self, fmi2Error, "%s: fmi2SerializedFMUstateSize: %s; nothing was done", self->name,
            size == NULL ? "size is NULL" : "not a live state of this instance");
        return fmi2Error;
    }
    *size = SER_HEADER + SER_PAYLOAD;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate state, fmi2Byte bytes[], size_t size)
{
    Instance *self = begin(c, "fmi2SerializeFMUstate", ALL_BUT_FATAL);
    if (self == NULL) return fmi2Error;
    const StateRecord *r = own_state(self, state);
    if (r == NULL || bytes == NULL || size < SER_HEADER + SER_PAYLOAD) {
        say(self, fmi2Error, "%s: fmi2SerializeFMUstate: %s; nothing was done", self->name,
            r == NULL ? "not a live state of this instance"
                      : (bytes == NULL ? "the buffer is NULL" : "the buffer is smaller than fmi2SerializedFMUstateSize"));
        return fmi2Error;
    }
    unsigned char *out = (unsigned char *)bytes, *p = out + SER_HEADER;
    p = put_f(p, r->t_next);
    p = put_f(p, r->h_prev);
    p = put_f(p, r->last_time);
    for (int k = 0; k < MODEL_NR; ++k) p = put_f(p, r->values.r[k]);
    for (int k = 0; k < MODEL_NI; ++k) p = put_u(p, (uint32_t)r->values.i[k], 4);
    for (int k = 0; k < MODEL_NB; ++k) *p++ = (unsigned char)(r->values.b[k] != 0);
    for (int k = 0; k < MODEL_HIDDEN_REALS; ++k) p = put_f(p, r->hidden_r[k]);
    for (int k = 0; k < MODEL_HIDDEN_WORDS; ++k) p = put_u(p, r->hidden_w[k], 8);
    unsigned char *h = out;
    memcpy(h, SER_MAGIC, 8);
    h = put_u(h + 8, SER_VERSION, 4);
    h = put_u(h, r->initialised ? 2u : (r->phase == PHASE_INIT ? 1u : 0u), 4);
    memset(h, 0, SER_GUID);
    memcpy(h, MODEL_GUID, strlen(MODEL_GUID) < SER_GUID ? strlen(MODEL_GUID) : SER_GUID);
    h = put_u(h + SER_GUID, SER_PAYLOAD, 8);
    put_u(h, crc32_of(out + SER_HEADER, SER_PAYLOAD), 4);
    return fmi2OK;
}

EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *state)
{
    Instance *self = begin(c, "fmi2DeSerializeFMUstate", ALL_BUT_FATAL);
    if (self == NULL) return fmi2Error;
    char why[400];
    const unsigned char *in = (const unsigned char *)bytes, *p = in;
    if (state == NULL || (bytes == NULL && size > 0)) {
        say(self, fmi2Error, "%s: fmi2DeSerializeFMUstate: %s is NULL; nothing was done", self->name,
            state == NULL ? "FMUstate" : "serializedState");
        return fmi2Error;
    }
    why[0] = '\0';
    if (size < SER_HEADER) {
        snprintf(why, sizeof why, "%zu bytes, fewer than the %d-byte header of a %s state", size, SER_HEADER,
                 MODEL_IDENTIFIER);
    } else if (memcmp(in, SER_MAGIC, 8) != 0) {
        snprintf(why, sizeof why, "the format tag is not %s (not a serialised state of this project's native FMUs)",
                 SER_MAGIC);
    } else {
        p = in + 8;
        uint64_t version = get_u(&p, 4), phase = get_u(&p, 4);
        char guid[SER_GUID + 1];
        memcpy(guid, p, SER_GUID);
        guid[SER_GUID] = '\0';
        p += SER_GUID;
        uint64_t n = get_u(&p, 8), crc = get_u(&p, 4);
        if (version != SER_VERSION)
            snprintf(why, sizeof why, "format version %u, this FMU reads version %u", (unsigned)version, SER_VERSION);
        else if (strcmp(guid, MODEL_GUID) != 0)
            snprintf(why, sizeof why, "a state of the FMU with GUID %.40s, this FMU is %s %s", guid, MODEL_IDENTIFIER,
                     MODEL_GUID);
        else if (phase > 2)
            snprintf(why, sizeof why, "phase %u, expected 0, 1 or 2", (unsigned)phase);
        else if (n != SER_PAYLOAD || size != SER_HEADER + SER_PAYLOAD)
            snprintf(why, sizeof why, "payload length %llu in the header and %zu bytes given; this FMU's states have %zu",
                     (unsigned long long)n, size - SER_HEADER, (size_t)SER_PAYLOAD);
        else if (crc32_of(in + SER_HEADER, SER_PAYLOAD) != crc)
            snprintf(why, sizeof why, "checksum mismatch (the bytes were altered or truncated)");
        if (why[0] == '\0') {
            StateRecord *r = calloc(1, sizeof *r);
            if (r == NULL) {
                say(self, fmi2Error, "%s: fmi2DeSerializeFMUstate: out of memory; nothing was done", self->name);
                return fmi2Error;
            }
            r->initialised = phase == 2;
            r->phase = phase == 2 ? PHASE_STEP : (phase == 1 ? PHASE_INIT : PHASE_INSTANTIATED);
            r->t_next = get_f(&p);
            r->h_prev = get_f(&p);
            r->last_time = get_f(&p);
            for (int k = 0; k < MODEL_NR; ++k) r->values.r[k] = get_f(&p);
            for (int k = 0; k < MODEL_NI; ++k) r->values.i[k] = (int)(int32_t)(uint32_t)get_u(&p, 4);
            for (int k = 0; k < MODEL_NB; ++k) r->values.b[k] = *p++;
            for (int k = 0; k < MODEL_HIDDEN_REALS; ++k) r->hidden_r[k] = get_f(&p);
            for (int k = 0; k < MODEL_HIDDEN_WORDS; ++k) r->hidden_w[k] = get_u(&p, 8);
            Model *built = calloc(1, sizeof *built); /* checked only, on the heap (see fmi2SetFMUstate) */
            if (built == NULL) {
                free(r);
                say(self, fmi2Error, "%s: fmi2DeSerializeFMUstate: out of memory; nothing was done", self->name);
                return fmi2Error;
            }
            const char *problem = record_problem(r, built, why, sizeof why);
            free(built);
            if (problem == NULL) {
                r->magic = STATE_MAGIC;
                r->next = self->states;
                self->states = r;
                *state = r;
                return fmi2OK;
            }
            free(r);
        }
    }
    say(self, fmi2Error, "%s: fmi2DeSerializeFMUstate: %s; the state is rejected", self->name, why);
    return fmi2Error;
}

/*
 * A stand-in for Ascension's ATC3DG library (3D Guidance trakSTAR / driveBAY API), for tests
 * and simulation.
 *
 * It implements the functions agonist_ros uses with the ABI of the vendor header ATC3DG.h
 * ("Revision for ATC3DGm 33.0.14.8", 02/10/2010): the same prototypes, enum values, struct
 * layouts, status bits and error codes, transcribed below. Built at test time:
 *
 *     cc -shared -fPIC -O2 -Wall -Wextra -pthread -o libatc3dg_standin.so atc3dg_standin.c
 *
 * (agonist_ros.sim.tracker_standin.build_standin does this). The poses come from a simulator
 * over UDP: InitializeBIRDSystem binds the address in the environment variable
 * AGONIST_ATC3DG_STANDIN ("host:port") and a thread applies every datagram it receives:
 *
 *   pose (little-endian): "A3DP", u8 version = 1, u8 n, u16 0, f64 time (s), then n times
 *       { f64 x, y, z (mm), f64 q[4] (the record's quaternion as the library reports it),
 *         u32 status bits (ORed into GetSensorStatus), u16 quality, u16 0 }  (16 + 64 n bytes)
 *   control: "A3DC", u8 version = 1, u8 frozen, u16 attached sensor mask, i32 record error
 *       (returned by Get*Record while non-zero), u32 status[8] (ORed into GetSensorStatus)
 *       (44 bytes); each control datagram replaces the whole failure state.
 *
 * AGONIST_ATC3DG_STANDIN_OPTIONS (optional, "key=value,..."): sensors=<ports, 1-8> (4),
 * transmitters=<1-4> (1), attached=<sensor mask> (all), init_error=<code returned by
 * InitializeBIRDSystem> (0). While frozen, poses are dropped: the records keep their time.
 * Until a sensor's first pose arrives its status is ALGORITHM_INITIALIZING (its record is
 * the identity at time 0).
 * The host must be little-endian (x86, ARM), as the datagrams are read in place.
 */

#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <pthread.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <time.h>
#include <unistd.h>

#define EXPORT __attribute__((visibility("default")))

/* ---- ATC3DG.h: types, constants, structures (the subset used) -------------------------- */
typedef unsigned long ULONG;
typedef unsigned short USHORT;
typedef short SHORT;
typedef int BOOL;
typedef ULONG DEVICE_STATUS;

enum BIRD_ERROR_CODES {
    BIRD_ERROR_SUCCESS = 0,
    BIRD_ERROR_ILLEGAL_COMMAND_PARAMETER = 6,
    BIRD_ERROR_PARAMETER_OUT_OF_RANGE = 7,
    BIRD_ERROR_COMMAND_TIME_OUT = 9,
    BIRD_ERROR_INCORRECT_PARAMETER_SIZE = 10,
    BIRD_ERROR_OPENING_DRIVER = 12,
    BIRD_ERROR_NO_DEVICES_FOUND = 14,
    BIRD_ERROR_INVALID_DEVICE_ID = 16,
    BIRD_ERROR_COMMAND_NOT_IMPLEMENTED = 24,
    BIRD_ERROR_NO_TRANSMITTER_RUNNING = 27,
    BIRD_ERROR_INCORRECT_RECORD_SIZE = 28,
    BIRD_ERROR_SYSTEM_UNINITIALIZED = 47,
    BIRD_ERROR_NO_SENSOR_ATTACHED = 52,
    BIRD_ERROR_LOST_CONNECTION = 65,
};

#define ERROR_FLAG 0x80000000u
#define WARNING_FLAG 0x40000000u
#define XMTR_ERROR_SOURCE 0x20000000u
#define RCVR_ERROR_SOURCE 0x10000000u

#define VALID_STATUS 0x00000000
#define NOT_ATTACHED 0x00000002
#define NON_EXISTENT 0x00000020
#define UNINITIALIZED 0x00000040
#define NO_TRANSMITTER_RUNNING 0x00000080
#define ALGORITHM_INITIALIZING 0x00002000

enum MESSAGE_TYPE { SIMPLE_MESSAGE, VERBOSE_MESSAGE };
enum SYSTEM_PARAMETER_TYPE {
    SELECT_TRANSMITTER, POWER_LINE_FREQUENCY, AGC_MODE, MEASUREMENT_RATE, MAXIMUM_RANGE,
    METRIC, VITAL_PRODUCT_DATA, POST_ERROR, DIAGNOSTIC_TEST, REPORT_RATE,
    COMMUNICATIONS_MEDIA, LOGGING, RESET, AUTOCONFIG, END_OF_LIST
};
enum SENSOR_PARAMETER_TYPE { DATA_FORMAT, ANGLE_ALIGN, HEMISPHERE };
enum AGC_MODE_TYPE { TRANSMITTER_AND_SENSOR_AGC, SENSOR_AGC_ONLY };
/* NO_FORMAT_SELECTED = 0, 7 SHORT, 7 DOUBLE, 7 ..._TIME_STAMP, 7 ..._TIME_Q formats */
enum DATA_FORMAT_TYPE { NO_FORMAT_SELECTED = 0, DOUBLE_POSITION_QUATERNION_TIME_Q = 28 };
enum DEVICE_TYPES {
    STANDARD_SENSOR, TYPE_800_SENSOR, STANDARD_TRANSMITTER, MINIBIRD_TRANSMITTER
};
#define ALL_SENSORS 0xffff

typedef struct tagTRANSMITTER_CONFIGURATION {
    ULONG serialNumber;
    USHORT boardNumber;
    USHORT channelNumber;
    enum DEVICE_TYPES type;
    BOOL attached;
} TRANSMITTER_CONFIGURATION;

typedef struct tagSENSOR_CONFIGURATION {
    ULONG serialNumber;
    USHORT boardNumber;
    USHORT channelNumber;
    enum DEVICE_TYPES type;
    BOOL attached;
} SENSOR_CONFIGURATION;

typedef struct tagSYSTEM_CONFIGURATION {
    double measurementRate;
    double powerLineFrequency;
    double maximumRange;
    enum AGC_MODE_TYPE agcMode;
    int numberBoards;
    int numberSensors;
    int numberTransmitters;
    int transmitterIDRunning;
    BOOL metric;
} SYSTEM_CONFIGURATION;

typedef struct tagDOUBLE_POSITION_QUATERNION_TIME_Q_RECORD {
    double x;
    double y;
    double z;
    double q[4];
    double time;
    USHORT quality;
} DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD;

/* ---- the stand-in's state ---------------------------------------------------------------- */
#define MAX_SENSORS 8
#define MAX_TRANSMITTERS 4
#define ENV_ADDRESS "AGONIST_ATC3DG_STANDIN"
#define ENV_OPTIONS "AGONIST_ATC3DG_STANDIN_OPTIONS"

static struct {
    pthread_mutex_t lock;
    pthread_cond_t changed;
    int initialized;
    int sock;
    pthread_t thread;
    int running;
    int n_sensors;
    int n_transmitters;
    unsigned attached;
    int transmitter;          /* selected transmitter, -1: none running */
    double rate;
    BOOL metric;
    int format[MAX_SENSORS];
    DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD rec[MAX_SENSORS];
    ULONG pose_status[MAX_SENSORS];
    ULONG injected_status[MAX_SENSORS];
    int record_error;
    int frozen;
    unsigned long generation; /* poses applied */
    unsigned long returned;   /* the generation GetSynchronousRecord returned last */
    int detail_code;          /* the code of the last failed call, and what went wrong */
    char detail[256];
} g = {.lock = PTHREAD_MUTEX_INITIALIZER, .changed = PTHREAD_COND_INITIALIZER, .sock = -1};

/* Remember why the call fails (GetErrorText adds it to the code's text); return the code. */
static int fail_with(int code, const char *detail)
{
    g.detail_code = code;
    snprintf(g.detail, sizeof(g.detail), "%s", detail);
    return code;
}

static int fail(unsigned code, const char *detail)
{
    return fail_with((int)(ERROR_FLAG | code), detail);
}

static void parse_options(int *init_error)
{
    const char *env = getenv(ENV_OPTIONS);
    char buf[256];
    char *save = NULL;
    g.n_sensors = 4;
    g.n_transmitters = 1;
    g.attached = 0xff;
    *init_error = 0;
    if (env == NULL)
        return;
    snprintf(buf, sizeof(buf), "%s", env);
    for (char *item = strtok_r(buf, ",", &save); item; item = strtok_r(NULL, ",", &save)) {
        long value = 0;
        char key[32];
        if (sscanf(item, "%31[^=]=%li", key, &value) != 2)
            continue;
        if (strcmp(key, "sensors") == 0 && value >= 1 && value <= MAX_SENSORS)
            g.n_sensors = (int)value;
        else if (strcmp(key, "transmitters") == 0 && value >= 1 && value <= MAX_TRANSMITTERS)
            g.n_transmitters = (int)value;
        else if (strcmp(key, "attached") == 0)
            g.attached = (unsigned)value;
        else if (strcmp(key, "init_error") == 0)
            *init_error = (int)value;
    }
}

static int attached(int sensor)
{
    return sensor >= 0 && sensor < g.n_sensors && ((g.attached >> sensor) & 1u);
}

static void apply_pose(const unsigned char *data, ssize_t len)
{
    int n = data[5];
    double t;
    if (len != 16 + 64 * (ssize_t)n || g.frozen)
        return;
    memcpy(&t, data + 8, 8);
    for (int i = 0; i < n && i < g.n_sensors; i++) {
        const unsigned char *p = data + 16 + 64 * i;
        double v[7];
        uint32_t status;
        uint16_t quality;
        memcpy(v, p, sizeof(v));
        memcpy(&status, p + 56, 4);
        memcpy(&quality, p + 60, 2);
        double scale = g.metric ? 1.0 : 1.0 / 25.4;   /* inches unless METRIC */
        g.rec[i].x = v[0] * scale;
        g.rec[i].y = v[1] * scale;
        g.rec[i].z = v[2] * scale;
        memcpy(g.rec[i].q, v + 3, sizeof(g.rec[i].q));
        g.rec[i].time = t;
        g.rec[i].quality = quality;
        g.pose_status[i] = status;
    }
    g.generation++;
}

static void apply_control(const unsigned char *data, ssize_t len)
{
    uint16_t mask;
    int32_t error;
    if (len != 44)
        return;
    g.frozen = data[5] != 0;
    memcpy(&mask, data + 6, 2);
    memcpy(&error, data + 8, 4);
    g.attached = mask;
    g.record_error = error;
    for (int i = 0; i < MAX_SENSORS; i++) {
        uint32_t status;
        memcpy(&status, data + 12 + 4 * i, 4);
        g.injected_status[i] = status;
    }
}

static void *receive(void *arg)
{
    unsigned char data[16 + 64 * MAX_SENSORS + 64];
    (void)arg;
    for (;;) {
        ssize_t len = recv(g.sock, data, sizeof(data), 0);
        pthread_mutex_lock(&g.lock);
        int running = g.running;
        if (running && len >= 8 && data[4] == 1) {
            if (memcmp(data, "A3DP", 4) == 0)
                apply_pose(data, len);
            else if (memcmp(data, "A3DC", 4) == 0)
                apply_control(data, len);
            pthread_cond_broadcast(&g.changed);
        }
        pthread_mutex_unlock(&g.lock);
        if (!running)
            return NULL;
    }
}

static int open_socket(void)
{
    const char *env = getenv(ENV_ADDRESS);
    char host[64];
    int port = 0;
    struct sockaddr_in addr;
    struct timeval tv = {0, 50000};
    char detail[200];
    if (env == NULL || sscanf(env, "%63[^:]:%d", host, &port) != 2 || port < 1 || port > 65535) {
        snprintf(detail, sizeof(detail), "stand-in: %s must be host:port, got %s", ENV_ADDRESS,
                 env ? env : "(unset)");
        return fail(BIRD_ERROR_NO_DEVICES_FOUND, detail);
    }
    memset(&addr, 0, sizeof(addr));
    addr.sin_family = AF_INET;
    addr.sin_port = htons((uint16_t)port);
    if (inet_pton(AF_INET, host, &addr.sin_addr) != 1) {
        snprintf(detail, sizeof(detail), "stand-in: %s: %s is not an IPv4 address", ENV_ADDRESS,
                 host);
        return fail(BIRD_ERROR_NO_DEVICES_FOUND, detail);
    }
    g.sock = socket(AF_INET, SOCK_DGRAM, 0);
    if (g.sock < 0 || setsockopt(g.sock, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof(tv)) != 0
            || bind(g.sock, (struct sockaddr *)&addr, sizeof(addr)) != 0) {
        snprintf(detail, sizeof(detail), "stand-in: cannot bind UDP %s:%d: %s", host, port,
                 strerror(errno));
        if (g.sock >= 0)
            close(g.sock);
        g.sock = -1;
        return fail(BIRD_ERROR_OPENING_DRIVER, detail);
    }
    return BIRD_ERROR_SUCCESS;
}

/* ---- the API ------------------------------------------------------------------------------ */
EXPORT int CloseBIRDSystem(void);

EXPORT int InitializeBIRDSystem(void)
{
    int init_error, err;
    if (g.initialized)
        CloseBIRDSystem();
    pthread_mutex_lock(&g.lock);
    parse_options(&init_error);
    pthread_mutex_unlock(&g.lock);
    if (init_error) {
        char detail[96];
        snprintf(detail, sizeof(detail), "stand-in: init_error=%d (%s)", init_error,
                 ENV_OPTIONS);
        return fail_with(init_error, detail);
    }
    err = open_socket();
    if (err)
        return err;
    pthread_mutex_lock(&g.lock);
    g.transmitter = -1;
    g.rate = 80.0;
    g.metric = 0;
    g.record_error = 0;
    g.frozen = 0;
    g.generation = 0;
    g.returned = 0;
    memset(g.rec, 0, sizeof(g.rec));
    memset(g.format, 0, sizeof(g.format));
    memset(g.injected_status, 0, sizeof(g.injected_status));
    for (int i = 0; i < MAX_SENSORS; i++) {
        g.rec[i].q[0] = 1.0;
        g.pose_status[i] = ALGORITHM_INITIALIZING;   /* until its first pose arrives */
    }
    g.running = 1;
    g.initialized = 1;
    pthread_mutex_unlock(&g.lock);
    if (pthread_create(&g.thread, NULL, receive, NULL) != 0) {
        CloseBIRDSystem();
        return fail(BIRD_ERROR_OPENING_DRIVER, "stand-in: cannot start its receive thread");
    }
    return BIRD_ERROR_SUCCESS;
}

EXPORT int CloseBIRDSystem(void)
{
    pthread_mutex_lock(&g.lock);
    int was = g.initialized;
    g.running = 0;
    g.initialized = 0;
    g.transmitter = -1;
    pthread_cond_broadcast(&g.changed);
    pthread_mutex_unlock(&g.lock);
    if (was) {
        pthread_join(g.thread, NULL);   /* the receive timeout is 50 ms */
        close(g.sock);
        g.sock = -1;
    }
    return BIRD_ERROR_SUCCESS;
}

EXPORT int GetBIRDSystemConfiguration(SYSTEM_CONFIGURATION *c)
{
    if (!g.initialized)
        return fail(BIRD_ERROR_SYSTEM_UNINITIALIZED, "InitializeBIRDSystem not called yet");
    pthread_mutex_lock(&g.lock);
    c->measurementRate = g.rate;
    c->powerLineFrequency = 60.0;
    c->maximumRange = 36.0;
    c->agcMode = TRANSMITTER_AND_SENSOR_AGC;
    c->numberBoards = 1;
    c->numberSensors = g.n_sensors;
    c->numberTransmitters = g.n_transmitters;
    c->transmitterIDRunning = g.transmitter;
    c->metric = g.metric;
    pthread_mutex_unlock(&g.lock);
    return BIRD_ERROR_SUCCESS;
}

EXPORT int GetSensorConfiguration(USHORT id, SENSOR_CONFIGURATION *c)
{
    if (!g.initialized)
        return fail(BIRD_ERROR_SYSTEM_UNINITIALIZED, "InitializeBIRDSystem not called yet");
    if (id >= g.n_sensors)
        return fail(BIRD_ERROR_INVALID_DEVICE_ID, "sensor ID out of range");
    pthread_mutex_lock(&g.lock);
    c->serialNumber = 1000 + id;
    c->boardNumber = 0;
    c->channelNumber = id;
    c->type = TYPE_800_SENSOR;
    c->attached = attached(id);
    pthread_mutex_unlock(&g.lock);
    return BIRD_ERROR_SUCCESS;
}

EXPORT int GetTransmitterConfiguration(USHORT id, TRANSMITTER_CONFIGURATION *c)
{
    if (!g.initialized)
        return fail(BIRD_ERROR_SYSTEM_UNINITIALIZED, "InitializeBIRDSystem not called yet");
    if (id >= g.n_transmitters)
        return fail(BIRD_ERROR_INVALID_DEVICE_ID, "transmitter ID out of range");
    c->serialNumber = 5000 + id;
    c->boardNumber = 0;
    c->channelNumber = id;
    c->type = MINIBIRD_TRANSMITTER;
    c->attached = 1;
    return BIRD_ERROR_SUCCESS;
}

static int sized(int size, int expected)
{
    char detail[128];
    if (size == expected)
        return BIRD_ERROR_SUCCESS;
    snprintf(detail, sizeof(detail), "parameter size %d, expected %d", size, expected);
    return fail(BIRD_ERROR_INCORRECT_PARAMETER_SIZE, detail);
}

EXPORT int SetSystemParameter(enum SYSTEM_PARAMETER_TYPE type, void *buf, int size)
{
    int err = BIRD_ERROR_SUCCESS;
    char detail[128];
    if (!g.initialized)
        return fail(BIRD_ERROR_SYSTEM_UNINITIALIZED, "InitializeBIRDSystem not called yet");
    pthread_mutex_lock(&g.lock);
    switch (type) {
    case SELECT_TRANSMITTER: {
        SHORT id;
        if ((err = sized(size, sizeof(SHORT))))
            break;
        memcpy(&id, buf, sizeof(id));
        if (id < -1 || id >= g.n_transmitters)
            err = fail(BIRD_ERROR_INVALID_DEVICE_ID, "transmitter ID out of range");
        else
            g.transmitter = id;
        break;
    }
    case MEASUREMENT_RATE: {
        double rate;
        if ((err = sized(size, sizeof(double))))
            break;
        memcpy(&rate, buf, sizeof(rate));
        if (!(rate >= 20.0 && rate <= 255.0)) {
            snprintf(detail, sizeof(detail), "measurement rate %g Hz outside 20 ... 255 Hz",
                     rate);
            err = fail(BIRD_ERROR_PARAMETER_OUT_OF_RANGE, detail);
        } else {
            g.rate = rate;
        }
        break;
    }
    case METRIC:
        if ((err = sized(size, sizeof(BOOL))))
            break;
        memcpy(&g.metric, buf, sizeof(BOOL));
        break;
    case POWER_LINE_FREQUENCY:
    case MAXIMUM_RANGE:
        err = sized(size, sizeof(double));
        break;
    case AGC_MODE:
        err = sized(size, sizeof(enum AGC_MODE_TYPE));
        break;
    default:
        err = fail(BIRD_ERROR_COMMAND_NOT_IMPLEMENTED, "not implemented by the stand-in");
    }
    pthread_mutex_unlock(&g.lock);
    return err;
}

EXPORT int GetSystemParameter(enum SYSTEM_PARAMETER_TYPE type, void *buf, int size)
{
    int err = BIRD_ERROR_SUCCESS;
    if (!g.initialized)
        return fail(BIRD_ERROR_SYSTEM_UNINITIALIZED, "InitializeBIRDSystem not called yet");
    pthread_mutex_lock(&g.lock);
    switch (type) {
    case SELECT_TRANSMITTER: {
        SHORT id = (SHORT)g.transmitter;
        if (!(err = sized(size, sizeof(SHORT))))
            memcpy(buf, &id, sizeof(id));
        break;
    }
    case MEASUREMENT_RATE:
        if (!(err = sized(size, sizeof(double))))
            memcpy(buf, &g.rate, sizeof(double));
        break;
    case METRIC:
        if (!(err = sized(size, sizeof(BOOL))))
            memcpy(buf, &g.metric, sizeof(BOOL));
        break;
    default:
        err = fail(BIRD_ERROR_COMMAND_NOT_IMPLEMENTED, "not implemented by the stand-in");
    }
    pthread_mutex_unlock(&g.lock);
    return err;
}

EXPORT int SetSensorParameter(USHORT id, enum SENSOR_PARAMETER_TYPE type, void *buf, int size)
{
    int err = BIRD_ERROR_SUCCESS;
    if (!g.initialized)
        return fail(BIRD_ERROR_SYSTEM_UNINITIALIZED, "InitializeBIRDSystem not called yet");
    if (id >= g.n_sensors)
        return fail(BIRD_ERROR_INVALID_DEVICE_ID, "sensor ID out of range");
    pthread_mutex_lock(&g.lock);
    if (!attached(id)) {
        err = fail_with((int)(ERROR_FLAG | RCVR_ERROR_SOURCE | ((unsigned)id << 16)
                              | BIRD_ERROR_NO_SENSOR_ATTACHED), "no sensor attached to this ID");
    } else if (type != DATA_FORMAT) {
        err = fail(BIRD_ERROR_COMMAND_NOT_IMPLEMENTED, "not implemented by the stand-in");
    } else if (!(err = sized(size, sizeof(enum DATA_FORMAT_TYPE)))) {
        int format;
        memcpy(&format, buf, sizeof(format));
        if (format != DOUBLE_POSITION_QUATERNION_TIME_Q)
            err = fail(BIRD_ERROR_COMMAND_NOT_IMPLEMENTED,
                       "the stand-in serves DOUBLE_POSITION_QUATERNION_TIME_Q only");
        else
            g.format[id] = format;
    }
    pthread_mutex_unlock(&g.lock);
    return err;
}

/* Get*Record with the lock held: checks, then copies the current records. */
static int copy_records(USHORT id, void *buf, int size)
{
    const int one = (int)sizeof(DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD);
    char detail[160];
    if (g.transmitter < 0)
        return fail(BIRD_ERROR_NO_TRANSMITTER_RUNNING, "there is no transmitter running");
    if (g.record_error)
        return fail_with(g.record_error, "stand-in: injected failure");
    if (id == ALL_SENSORS) {
        if (size != one * g.n_sensors) {
            snprintf(detail, sizeof(detail), "record size %d, expected %d sensors x %d bytes",
                     size, g.n_sensors, one);
            return fail(BIRD_ERROR_INCORRECT_RECORD_SIZE, detail);
        }
        for (int i = 0; i < g.n_sensors; i++)
            if (attached(i) && g.format[i] != DOUBLE_POSITION_QUATERNION_TIME_Q)
                return fail(BIRD_ERROR_INCORRECT_RECORD_SIZE, "data format not selected");
        memcpy(buf, g.rec, (size_t)size);
        return BIRD_ERROR_SUCCESS;
    }
    if (id >= g.n_sensors)
        return fail(BIRD_ERROR_INVALID_DEVICE_ID, "sensor ID out of range");
    if (!attached(id))
        return fail(BIRD_ERROR_NO_SENSOR_ATTACHED, "no sensor attached to this ID");
    if (size != one || g.format[id] != DOUBLE_POSITION_QUATERNION_TIME_Q)
        return fail(BIRD_ERROR_INCORRECT_RECORD_SIZE,
                    "data record size does not match data format size");
    memcpy(buf, &g.rec[id], (size_t)one);
    return BIRD_ERROR_SUCCESS;
}

EXPORT int GetAsynchronousRecord(USHORT id, void *buf, int size)
{
    int err;
    if (!g.initialized)
        return fail(BIRD_ERROR_SYSTEM_UNINITIALIZED, "InitializeBIRDSystem not called yet");
    pthread_mutex_lock(&g.lock);
    err = copy_records(id, buf, size);
    pthread_mutex_unlock(&g.lock);
    return err;
}

EXPORT int GetSynchronousRecord(USHORT id, void *buf, int size)
{
    int err = BIRD_ERROR_SUCCESS;
    struct timespec deadline;
    if (!g.initialized)
        return fail(BIRD_ERROR_SYSTEM_UNINITIALIZED, "InitializeBIRDSystem not called yet");
    pthread_mutex_lock(&g.lock);
    double wait = 3.0 / g.rate;
    clock_gettime(CLOCK_REALTIME, &deadline);
    deadline.tv_sec += (time_t)wait;
    deadline.tv_nsec += (long)((wait - (double)(time_t)wait) * 1e9);
    if (deadline.tv_nsec >= 1000000000L) {
        deadline.tv_sec += 1;
        deadline.tv_nsec -= 1000000000L;
    }
    while (g.initialized && g.generation == g.returned && err == 0)
        err = pthread_cond_timedwait(&g.changed, &g.lock, &deadline);
    if (!g.initialized)
        err = fail(BIRD_ERROR_SYSTEM_UNINITIALIZED, "closed while waiting");
    else if (g.generation == g.returned)
        err = fail(BIRD_ERROR_COMMAND_TIME_OUT, "no new measurement within 3 periods");
    else if ((err = copy_records(id, buf, size)) == BIRD_ERROR_SUCCESS)
        g.returned = g.generation;
    pthread_mutex_unlock(&g.lock);
    return err;
}

EXPORT DEVICE_STATUS GetSensorStatus(USHORT id)
{
    DEVICE_STATUS status;
    if (!g.initialized)
        return UNINITIALIZED;
    if (id >= g.n_sensors)
        return NON_EXISTENT;
    pthread_mutex_lock(&g.lock);
    status = g.pose_status[id] | g.injected_status[id];
    if (!attached(id))
        status |= NOT_ATTACHED;
    if (g.transmitter < 0)
        status |= NO_TRANSMITTER_RUNNING;
    pthread_mutex_unlock(&g.lock);
    return status;
}

static const char *error_name(int code)
{
    switch (code & 0xffff) {
    case BIRD_ERROR_SUCCESS: return "No error";
    case BIRD_ERROR_ILLEGAL_COMMAND_PARAMETER: return "illegal PARAMETER_TYPE passed to driver";
    case BIRD_ERROR_PARAMETER_OUT_OF_RANGE: return "PARAMETER_TYPE legal, but PARAMETER out of range";
    case BIRD_ERROR_COMMAND_TIME_OUT: return "time out before response from target board";
    case BIRD_ERROR_INCORRECT_PARAMETER_SIZE: return "size of parameter passed is incorrect";
    case BIRD_ERROR_OPENING_DRIVER: return "couldn't start driver";
    case BIRD_ERROR_NO_DEVICES_FOUND: return "no BIRDs were found anywhere";
    case BIRD_ERROR_INVALID_DEVICE_ID: return "device ID out of range";
    case BIRD_ERROR_COMMAND_NOT_IMPLEMENTED: return "valid command, not implemented yet";
    case BIRD_ERROR_NO_TRANSMITTER_RUNNING: return "there is no transmitter running";
    case BIRD_ERROR_INCORRECT_RECORD_SIZE: return "data record size does not match data format size";
    case BIRD_ERROR_SYSTEM_UNINITIALIZED: return "InitializeBIRDSystem not called yet";
    case BIRD_ERROR_NO_SENSOR_ATTACHED: return "No sensor attached to this ID";
    case BIRD_ERROR_LOST_CONNECTION: return "USB connection has been lost";
    default: return "undocumented error code";
    }
}

EXPORT int GetErrorText(int code, char *buf, int size, enum MESSAGE_TYPE type)
{
    if (buf == NULL || size <= 0)
        return fail(BIRD_ERROR_INCORRECT_PARAMETER_SIZE, "no buffer");
    (void)type;
    if (code == g.detail_code && g.detail[0])
        snprintf(buf, (size_t)size, "%s (%s)", error_name(code), g.detail);
    else
        snprintf(buf, (size_t)size, "%s", error_name(code));
    return BIRD_ERROR_SUCCESS;
}

/* ---- not part of the vendor API: sizes and offsets for the ABI test -------------------- */
EXPORT long StandinLayout(const char *what)
{
#define LAYOUT(name, expr) if (strcmp(what, name) == 0) return (long)(expr)
    LAYOUT("SYSTEM_CONFIGURATION", sizeof(SYSTEM_CONFIGURATION));
    LAYOUT("SYSTEM_CONFIGURATION.numberSensors", offsetof(SYSTEM_CONFIGURATION, numberSensors));
    LAYOUT("SYSTEM_CONFIGURATION.metric", offsetof(SYSTEM_CONFIGURATION, metric));
    LAYOUT("SENSOR_CONFIGURATION", sizeof(SENSOR_CONFIGURATION));
    LAYOUT("SENSOR_CONFIGURATION.boardNumber", offsetof(SENSOR_CONFIGURATION, boardNumber));
    LAYOUT("SENSOR_CONFIGURATION.type", offsetof(SENSOR_CONFIGURATION, type));
    LAYOUT("SENSOR_CONFIGURATION.attached", offsetof(SENSOR_CONFIGURATION, attached));
    LAYOUT("TRANSMITTER_CONFIGURATION", sizeof(TRANSMITTER_CONFIGURATION));
    LAYOUT("DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD",
           sizeof(DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD));
    LAYOUT("DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD.q",
           offsetof(DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD, q));
    LAYOUT("DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD.time",
           offsetof(DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD, time));
    LAYOUT("DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD.quality",
           offsetof(DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD, quality));
    LAYOUT("DEVICE_STATUS", sizeof(DEVICE_STATUS));
    LAYOUT("enum", sizeof(enum DATA_FORMAT_TYPE));
#undef LAYOUT
    return -1;
}

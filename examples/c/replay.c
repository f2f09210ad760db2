/* Replay a recorded episode through a cedm policy from C, with teacher forcing.
 *
 *   replay POLICY.safetensors TRAJECTORY.safetensors
 *
 * prints one line per step: the step index and the predicted action, each value with 9
 * significant digits (enough to give back the exact float). It does what
 * `cedm replay --feed recorded` does, through the C ABI (capi/include/cedm.h); `make capi`
 * checks that the two agree.
 *
 * The trajectory holds observations [T,S], actions [T,A] and rewards [T], all float32. A
 * safetensors file is an 8-byte little-endian header length, a JSON header naming each tensor's
 * dtype, shape and byte range, then the raw data; read_tensor below reads just enough of that
 * JSON for such a file (no library needed). */
#define _POSIX_C_SOURCE 200809L /* fstat */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "cedm.h"

static void die_cedm(const char *what, int rc) {
    char msg[1024];
    cedm_last_error(msg, sizeof msg);
    fprintf(stderr, "replay: %s failed with code %d: %s\n", what, rc, msg);
    exit(1);
}

static void die(const char *path, const char *why) {
    fprintf(stderr, "replay: %s: %s\n", path, why);
    exit(1);
}

/* The whole file in a malloc'd buffer; `what` names the file it should be ("a policy file").
 * A folder opens, but its size reads as a huge number (the malloc then fails, which used to
 * be reported as "out of memory"): it is refused, and anything else but a regular file, first. */
static uint8_t *read_file(const char *path, const char *what, size_t *size) {
    char why[256];
    FILE *f = fopen(path, "rb");
    if (!f) die(path, "cannot open");
    struct stat st;
    if (fstat(fileno(f), &st) != 0) die(path, "cannot stat");
    if (S_ISDIR(st.st_mode)) {
        snprintf(why, sizeof why, "is a folder; give %s", what);
        die(path, why);
    }
    if (!S_ISREG(st.st_mode)) {
        snprintf(why, sizeof why, "is not a regular file; give %s", what);
        die(path, why);
    }
    if (fseek(f, 0, SEEK_END) != 0) die(path, "cannot seek");
    long n = ftell(f);
    if (n < 0) die(path, "cannot tell its size");
    rewind(f);
    uint8_t *buf = malloc(n > 0 ? (size_t)n : 1);
    if (!buf) die(path, "out of memory");
    if (fread(buf, 1, (size_t)n, f) != (size_t)n) die(path, "short read");
    fclose(f);
    *size = (size_t)n;
    return buf;
}

/* Skip JSON whitespace. */
static const char *ws(const char *p, const char *end) {
    while (p < end && (*p == ' ' || *p == '\n' || *p == '\r' || *p == '\t')) p++;
    return p;
}

/* After `"key"` and a colon inside [p, end), or NULL. */
static const char *field(const char *p, const char *end, const char *key) {
    size_t k = strlen(key);
    for (; p + k + 2 <= end; p++) {
        if (p[0] == '"' && memcmp(p + 1, key, k) == 0 && p[k + 1] == '"') {
            const char *q = ws(p + k + 2, end);
            if (q < end && *q == ':') return ws(q + 1, end);
        }
    }
    return NULL;
}

/* Parse `[n, n, ...]` of up to `cap` unsigned integers; returns the count, or -1. */
static int int_list(const char *p, const char *end, unsigned long long *out, int cap) {
    if (!p || p >= end || *p != '[') return -1;
    p = ws(p + 1, end);
    int n = 0;
    if (p < end && *p == ']') return 0;
    while (p < end) {
        if (n == cap || *p < '0' || *p > '9') return -1;
        unsigned long long v = 0;
        while (p < end && *p >= '0' && *p <= '9') v = v * 10 + (unsigned long long)(*p++ - '0');
        out[n++] = v;
        p = ws(p, end);
        if (p < end && *p == ']') return n;
        if (p >= end || *p != ',') return -1;
        p = ws(p + 1, end);
    }
    return -1;
}

/* A float32 tensor `name` of shape [rows] (cols == 0) or [rows, cols], copied into a malloc'd
 * array; exits with a message if the file does not hold one. */
static float *read_tensor(const char *path, const uint8_t *file, size_t size, const char *name,
                          size_t cols, size_t *rows) {
    if (size < 8) die(path, "too short for a safetensors file");
    unsigned long long hlen = 0;
    for (int i = 7; i >= 0; i--) hlen = (hlen << 8) | file[i];
    if (hlen > size - 8) die(path, "header length runs past the end of the file");
    const char *h = (const char *)file + 8, *hend = h + hlen;
    const uint8_t *data = file + 8 + hlen;
    size_t data_size = size - 8 - (size_t)hlen;

    /* the tensor's entry: {"dtype":..., "shape":[...], "data_offsets":[a, b]} */
    const char *obj = field(h, hend, name);
    if (!obj || *obj != '{') {
        fprintf(stderr, "replay: %s: no tensor '%s'\n", path, name);
        exit(1);
    }
    const char *obj_end = memchr(obj, '}', (size_t)(hend - obj));
    if (!obj_end) die(path, "malformed header");
    const char *dt = field(obj, obj_end, "dtype");
    if (!dt || obj_end - dt < 5 || memcmp(dt, "\"F32\"", 5) != 0) {
        fprintf(stderr, "replay: %s: '%s' is not float32 (F32)\n", path, name);
        exit(1);
    }
    unsigned long long shape[2], off[2];
    int nd = int_list(field(obj, obj_end, "shape"), obj_end, shape, 2);
    if (nd != (cols ? 2 : 1) || (cols && shape[1] != cols)) {
        fprintf(stderr, "replay: %s: '%s' should have shape [T%s], as the policy needs", path,
                name, cols ? ", dim" : "");
        if (cols) fprintf(stderr, " (dim = %zu)", cols);
        fprintf(stderr, "\n");
        exit(1);
    }
    if (int_list(field(obj, obj_end, "data_offsets"), obj_end, off, 2) != 2 || off[0] > off[1] ||
        off[1] > data_size)
        die(path, "bad data_offsets");
    size_t count = (size_t)shape[0] * (cols ? cols : 1);
    if (off[1] - off[0] != count * sizeof(float)) die(path, "data_offsets disagree with shape");

    float *v = malloc(count ? count * sizeof(float) : 1);
    if (!v) die(path, "out of memory");
    /* the data is little-endian; memcpy also avoids any alignment assumption */
    memcpy(v, data + off[0], count * sizeof(float));
    *rows = (size_t)shape[0];
    return v;
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: %s POLICY.safetensors TRAJECTORY.safetensors\n", argv[0]);
        return 2;
    }
    const uint16_t one = 1;
    if (*(const uint8_t *)&one != 1) die(argv[0], "needs a little-endian machine");

    size_t psize, tsize;
    uint8_t *pbytes = read_file(argv[1], "a policy file (.safetensors)", &psize);
    cedm_policy *policy = NULL;
    int rc = cedm_policy_new(pbytes, psize, &policy);
    free(pbytes); /* the policy keeps its own copy of what it needs */
    if (rc != CEDM_OK) die_cedm("cedm_policy_new", rc);

    size_t s_dim, a_dim, k;
    if ((rc = cedm_policy_dims(policy, &s_dim, &a_dim, &k)) != CEDM_OK)
        die_cedm("cedm_policy_dims", rc);

    uint8_t *traj = read_file(argv[2], "a trajectory file (.safetensors)", &tsize);
    size_t t_obs, t_act, t_rew;
    float *obs = read_tensor(argv[2], traj, tsize, "observations", s_dim, &t_obs);
    float *act = read_tensor(argv[2], traj, tsize, "actions", a_dim, &t_act);
    float *rew = read_tensor(argv[2], traj, tsize, "rewards", 0, &t_rew);
    free(traj);
    if (t_obs != t_rew || t_act != t_rew || t_rew == 0)
        die(argv[2], "observations, actions and rewards must have the same, non-zero, length");

    fprintf(stderr, "replay: state_dim %zu, act_dim %zu, context %zu, %zu steps\n", s_dim, a_dim,
            k, t_rew);
    float *a = malloc(a_dim * sizeof(float));
    if (!a) die(argv[0], "out of memory");
    if ((rc = cedm_policy_reset(policy)) != CEDM_OK) die_cedm("cedm_policy_reset", rc);
    size_t t = 0;
    for (; t < t_rew; t++) {
        double last_reward = t == 0 ? 0.0 : (double)rew[t - 1];
        rc = cedm_policy_step(policy, obs + t * s_dim, s_dim, last_reward, a, a_dim);
        if (rc == CEDM_ERR_EPISODE_END) break; /* max_ep_len or the end of a histogram target */
        if (rc != CEDM_OK) die_cedm("cedm_policy_step", rc);
        /* teacher forcing: the context holds the action that was recorded, not the prediction */
        if ((rc = cedm_policy_feed_action(policy, act + t * a_dim, a_dim)) != CEDM_OK)
            die_cedm("cedm_policy_feed_action", rc);
        printf("%zu", t);
        for (size_t i = 0; i < a_dim; i++) printf(" %.9g", (double)a[i]);
        printf("\n");
    }
    if (t < t_rew) fprintf(stderr, "replay: the policy stopped after %zu of %zu steps\n", t, t_rew);

    cedm_policy_free(policy);
    free(a);
    free(obs);
    free(act);
    free(rew);
    return t > 0 ? 0 : 1;
}

/*
 * LD_PRELOAD shim for linux.uml (user-mode Linux 6.1) on hosts with a large XSAVE area.
 *
 * Why: UML 6.1 saves and restores its processes' FPU state with
 * PTRACE_{GET,SET}REGSET NT_X86_XSTATE and a fixed buffer sized for x87/SSE/AVX
 * (832 bytes). The host kernel insists that a SETREGSET of the xstate passes the
 * whole XSAVE area (fpu_user_cfg.max_size: 2.7 KB with AVX-512, 11 KB with AMX) and
 * answers EFAULT otherwise, so on such a CPU UML's first process dies with
 * "ptrace set fp regs failed, errno = 14" and the kernel panics. Newer UML sizes
 * the buffer from the host; Debian 12's does not.
 *
 * What: keep, per UML buffer address (one per UML task), a full-size shadow of the
 * task's XSAVE area. A short GET fills the shadow and copies the prefix UML asked
 * for; a short SET lays UML's prefix over the shadow and sets the whole area. The
 * state beyond the prefix (AVX-512, AMX) thus follows the task it belongs to.
 * Every other ptrace request goes straight to glibc.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif
#define PROBE_BYTES (64 * 1024)
#define BUCKETS 4096

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

struct shadow {
    void *key;
    unsigned char *buf;
    struct shadow *next;
};

static ptrace_fn real_ptrace;
static size_t full_bytes;
static struct shadow *table[BUCKETS];

static long call_real(int request, pid_t pid, void *addr, void *data)
{
    if (!real_ptrace)
        real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    return real_ptrace(request, pid, addr, data);
}

static size_t xstate_bytes(pid_t pid)
{
    if (full_bytes == 0) {
        unsigned char *probe = calloc(1, PROBE_BYTES);
        struct iovec iov = {probe, PROBE_BYTES};
        if (probe && call_real(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE, &iov) == 0)
            full_bytes = iov.iov_len;
        free(probe);
    }
    return full_bytes;
}

static unsigned char *shadow_for(void *key, int create)
{
    size_t bucket = ((uintptr_t)key >> 4) % BUCKETS;
    for (struct shadow *s = table[bucket]; s; s = s->next)
        if (s->key == key)
            return s->buf;
    if (!create)
        return NULL;
    struct shadow *s = calloc(1, sizeof *s);
    if (!s)
        return NULL;
    s->buf = calloc(1, full_bytes);
    if (!s->buf) {
        free(s);
        return NULL;
    }
    s->key = key;
    s->next = table[bucket];
    table[bucket] = s;
    return s->buf;
}

long ptrace(enum __ptrace_request request, ...)
{
    va_list ap;
    va_start(ap, request);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);

    if ((request != PTRACE_GETREGSET && request != PTRACE_SETREGSET) ||
        (uintptr_t)addr != NT_X86_XSTATE || data == NULL)
        return call_real(request, pid, addr, data);

    struct iovec *iov = data;
    size_t full = xstate_bytes(pid);
    if (full == 0 || iov->iov_len >= full)
        return call_real(request, pid, addr, data);

    size_t want = iov->iov_len;
    if (request == PTRACE_GETREGSET) {
        unsigned char *buf = shadow_for(iov->iov_base, 1);
        if (!buf)
            return call_real(request, pid, addr, data);
        struct iovec whole = {buf, full};
        long rc = call_real(PTRACE_GETREGSET, pid, addr, &whole);
        if (rc == 0) {
            memcpy(iov->iov_base, buf, want);
            iov->iov_len = want;
        }
        return rc;
    }

    unsigned char *buf = shadow_for(iov->iov_base, 0);
    if (!buf) {
        /* A task UML never read back (a fresh fork): start from the live area. */
        buf = shadow_for(iov->iov_base, 1);
        if (!buf)
            return call_real(request, pid, addr, data);
        struct iovec whole = {buf, full};
        if (call_real(PTRACE_GETREGSET, pid, addr, &whole) != 0)
            return call_real(request, pid, addr, data);
    }
    memcpy(buf, iov->iov_base, want);
    struct iovec whole = {buf, full};
    return call_real(PTRACE_SETREGSET, pid, addr, &whole);
}

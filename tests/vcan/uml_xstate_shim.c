/* LD_PRELOAD shim for User-Mode Linux 6.1 on hosts whose XSAVE area is larger than UML's buffer
 * (Intel AMX: ~11 KB).  The host refuses PTRACE_SETREGSET(NT_X86_XSTATE) unless the whole area is
 * given; UML 6.1 gives its own smaller buffer, the call fails, and every guest process dies of SIGSEGV
 * ("Attempted to kill init! exitcode=0x0000000b").  Here a short SETREGSET is completed: the tracee's
 * full area is read, UML's bytes laid over its start, and the whole area written back. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <elf.h>
#include <stdarg.h>
#include <string.h>
#define PTRACE_GETREGSET 0x4204
#define PTRACE_SETREGSET 0x4205
#include <sys/types.h>
#include <sys/uio.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif
#define FULL_XSTATE_MAX (64 * 1024)

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

long ptrace(int request, ...) {
    static ptrace_fn real;
    static __thread unsigned char full[FULL_XSTATE_MAX];
    va_list args;
    va_start(args, request);
    pid_t pid = va_arg(args, pid_t);
    void *addr = va_arg(args, void *);
    void *data = va_arg(args, void *);
    va_end(args);
    if (!real) real = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    if (request == PTRACE_SETREGSET && (long)addr == NT_X86_XSTATE && data) {
        struct iovec *given = data;
        struct iovec whole = {full, sizeof full};
        if (real(PTRACE_GETREGSET, pid, addr, &whole) == 0 && given->iov_len < whole.iov_len) {
            memcpy(full, given->iov_base, given->iov_len);
            return real(PTRACE_SETREGSET, pid, addr, &whole);
        }
    }
    return real(request, pid, addr, data);
}

/* LD_PRELOAD shim for user-mode Linux on hosts with large x86 XSAVE state (AVX-512, AMX).
 *
 * UML 6.1 hands ptrace(PTRACE_GETREGSET / PTRACE_SETREGSET, NT_X86_XSTATE) a buffer sized for the
 * features it knows; where the host's XSAVE area is larger the kernel refuses it (EFAULT) and the
 * guest dies at boot ("ptrace set fp regs failed, errno = 14"). This shim passes a buffer of the
 * host's full XSAVE size (CPUID leaf 0xD) and copies UML's part in and out. Other calls pass through.
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <dlfcn.h>
#include <elf.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

static size_t host_xstate_size(void) {
    unsigned eax, ebx, ecx, edx;
    if (!__get_cpuid_count(0xd, 0, &eax, &ebx, &ecx, &edx)) return 0;
    return ecx; /* bytes needed for every feature the CPU supports */
}

long ptrace(enum __ptrace_request request, ...) {
    static ptrace_fn real;
    va_list ap;
    va_start(ap, request);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);
    if (!real) real = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    if ((request == PTRACE_GETREGSET || request == PTRACE_SETREGSET) && (long)addr == NT_X86_XSTATE && data) {
        struct iovec *iov = data;
        size_t full = host_xstate_size();
        if (full > iov->iov_len) {
            void *buf = calloc(1, full);
            struct iovec big = {buf, full};
            long r = buf ? real(PTRACE_GETREGSET, pid, addr, &big) : -1;
            if (r == 0 && request == PTRACE_GETREGSET) {
                size_t n = big.iov_len < iov->iov_len ? big.iov_len : iov->iov_len;
                memcpy(iov->iov_base, buf, n);
                iov->iov_len = n;
            } else if (r == 0) {
                memcpy(buf, iov->iov_base, iov->iov_len); /* UML's state over the current full state */
                big.iov_len = full;
                r = real(PTRACE_SETREGSET, pid, addr, &big);
            }
            free(buf);
            return r;
        }
    }
    return real(request, pid, addr, data);
}

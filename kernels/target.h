/* Target features for the whole kernel file, included first by each kernel file (no include
   guard: a program built from several files pushes once per file), which ends with
       #if TARGET_CLWB
       #pragma clang attribute pop
       #endif

   Compile-time constants (host/device.py: adds_clwb):
     TARGET_CLWB 0|1  1: every function is compiled with the CLWB feature. PoCL's "distro" kernel
                      library for AVX-512 CPUs (the pip wheel's) is built for skylake-avx512, which
                      has CLWB; LLVM 14 leaves it out of some CPUs that have it (rocketlake), and it
                      inlines no function into one lacking the callee's features. Without it every
                      builtin (fmax, fabs, select, the atomics) stays a call, and PoCL vectorises
                      no loop over work-items that holds a call, so the kernels run much slower
                      (docs/architecture.md, "PoCL's builtins"). The host sets it for PoCL CPU
                      devices only, where the CPU has CLWB, so no instruction the CPU lacks can
                      appear. */
#if TARGET_CLWB
#pragma clang attribute push (__attribute__((target("clwb"))), apply_to = function)
#endif

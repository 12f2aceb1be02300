/* The target every function of a kernel file is compiled for, included first by each kernel file
   (no include guard: a program built from several files pushes once per file), which ends with
       #ifdef TARGET_ARCH
       #pragma clang attribute pop
       #endif

   Compile-time constants (host/cpu.py: target_arch):
     TARGET_ARCH   an LLVM CPU name, or not defined. Defined on PoCL CPU devices whose kernel
                   library (the pip wheel's builtins: fmax, select, the atomics, ...) is compiled for
                   another CPU than the device compiles for (haswell against znver1, skylake-avx512
                   against rocketlake): LLVM inlines no function into one lacking any of the callee's
                   features, so every builtin stayed a call and PoCL vectorised no loop holding one.
                   Compiled for the library's CPU, they inline. The host defines it only where the
                   CPU has every instruction set that CPU implies. */
#ifdef TARGET_ARCH
#define TARGET_STR_(...) #__VA_ARGS__
#define TARGET_STR(...) TARGET_STR_(__VA_ARGS__)
#pragma clang attribute push (__attribute__((target(TARGET_STR(arch=TARGET_ARCH)))), apply_to = function)
#endif

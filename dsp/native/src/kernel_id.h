/* The two symbols every kernel exports for dsp.native.library's load check:
 * NAME_abi() (the interface version its Python wrapper expects; bump it when a signature or
 * an array layout changes) and NAME_src_hash() (the digest of the source and the headers it
 * includes, passed by setup.py as -DSRC_HASH=...; 0 in a build without it, which the loader
 * reports as stale).
 */
#ifndef KERNEL_ID_H
#define KERNEL_ID_H

#ifndef SRC_HASH
#define SRC_HASH 0ULL
#endif

#define DEFINE_KERNEL_ID(NAME, ABI)                                                         \
    int NAME##_abi(void) { return (ABI); }                                                  \
    unsigned long long NAME##_src_hash(void) { return SRC_HASH; }

#endif

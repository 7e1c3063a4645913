// SplitMix64's finaliser (Steele, Lea & Flood 2014, "Fast splittable pseudorandom number generators"): the j-th
// word of the stream keyed by `key` is mix64(key + j * 0x9E3779B97F4A7C15). Shared by the kernels that draw random
// numbers (envs/bandits/pulls.cpp, modules/bandits/thompson.cpp).
#ifndef RLBLOCKS_SPLITMIX64_H
#define RLBLOCKS_SPLITMIX64_H
#include <torch/extension.h>
#include <cmath>
#include <cstdint>
#include <vector>

static inline uint64_t mix64(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}

#endif  // RLBLOCKS_SPLITMIX64_H

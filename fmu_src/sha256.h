/* SHA-256 (FIPS 180-4) and HMAC-SHA256 (RFC 2104) for the network FMUs' secoc profile: the FMU carries
 * its own, so that it needs no library of the machine it is loaded on. An HMAC key's inner and outer
 * states are computed once (hmac_key), so a frame's MAC costs two compressions. */
#ifndef GRAPPLE_SHA256_H
#define GRAPPLE_SHA256_H

#include <stddef.h>
#include <stdint.h>

#ifndef GRAPPLE_INTERNAL
#define GRAPPLE_INTERNAL
#endif

typedef struct {
    uint32_t h[8];
    uint64_t length; /* bytes hashed so far */
    uint8_t block[64];
    size_t used;
} sha256_state;

typedef struct {
    sha256_state inner, outer; /* after the key's ipad and opad blocks */
} hmac_sha256_key;

GRAPPLE_INTERNAL void sha256_init(sha256_state *s);
GRAPPLE_INTERNAL void sha256_update(sha256_state *s, const uint8_t *data, size_t n);
GRAPPLE_INTERNAL void sha256_final(sha256_state *s, uint8_t out[32]);
GRAPPLE_INTERNAL void hmac_key(hmac_sha256_key *k, const uint8_t *key, size_t n);
/* HMAC-SHA256 of the concatenation of `parts` data pieces */
GRAPPLE_INTERNAL void hmac_sha256(const hmac_sha256_key *k, const uint8_t *const *data, const size_t *sizes, int parts,
                                  uint8_t out[32]);

#endif

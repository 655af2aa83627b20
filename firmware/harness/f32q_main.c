/* Host harness for tests/test_f32q.py: runs firmware/core/f32q.h on binary
 * records from stdin and answers on stdout (native byte order).
 *
 *   record (5 x uint32): op, x, k_mul, k_shift, limit
 *     op 0  decode: x = float32 bits; answers status, value (value 0 when rejected)
 *     op 1  encode: x = int32 v (two's complement); answers float32 bits, 0
 *     op 2  negate: x = float32 bits; answers bits ^ sign, 0
 *   after the last record: the f32q_rejects counts of every decode (nan, inf, denormal, range)
 *
 * Only the harness uses stdio; f32q.h has no I/O and no floating point. */
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "f32q.h"

int main(void)
{
    uint32_t rec[5];
    uint32_t ans[2];
    f32q_rejects rej;
    memset(&rej, 0, sizeof rej);
    while (fread(rec, sizeof rec, 1, stdin) == 1) {
        f32q_scale sc;
        int32_t v = 0;
        sc.k_mul = rec[2];
        sc.k_shift = (int32_t)rec[3];
        ans[0] = 0u;
        ans[1] = 0u;
        if (rec[0] == 0u) {
            f32q_status s = f32q_decode(rec[1], sc, rec[4], &v);
            f32q_count(&rej, s);
            ans[0] = (uint32_t)s;
            ans[1] = (uint32_t)v;
        } else if (rec[0] == 1u) {
            int32_t x;
            memcpy(&x, &rec[1], sizeof x);
            ans[0] = f32q_encode(x, sc);
        } else if (rec[0] == 2u) {
            ans[0] = f32q_negate(rec[1]);
        } else {
            fprintf(stderr, "f32q_main: unknown op %u\n", (unsigned)rec[0]);
            return 2;
        }
        if (fwrite(ans, sizeof ans, 1, stdout) != 1) {
            return 1;
        }
    }
    {
        uint32_t counts[4];
        counts[0] = rej.nan;
        counts[1] = rej.inf;
        counts[2] = rej.denormal;
        counts[3] = rej.range;
        if (fwrite(counts, sizeof counts, 1, stdout) != 1) {
            return 1;
        }
    }
    return 0;
}

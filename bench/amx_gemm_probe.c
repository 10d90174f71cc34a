/* The kernel's AMX product (amx_gemm in ira/_update.c) in a tight loop, hot caches: its
 * packing of A and of B alone, the whole call, and MKL's cblas_gemm_bf16bf16f32 on the same
 * operands, at the update's 256-wide shapes; best CPU time of 200 calls each.
 *
 *   gcc -O3 -std=gnu11 -march=native -ffp-contract=off -fno-math-errno -Iira \
 *       bench/amx_gemm_probe.c -o /tmp/amx_gemm_probe -lm -ldl
 *   /tmp/amx_gemm_probe "$(python -c 'import torch, os; print(os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so"))')"
 */
#include "_update.c"
#include <dlfcn.h>
#include <stdio.h>
#include <time.h>

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

int main(int argc, char **argv) {
    if (argc < 2 || !upd_amx_available()) {
        fprintf(stderr, "error: needs AMX and the path of libtorch_cpu.so\n");
        return 2;
    }
    void *lib = dlopen(argv[1], RTLD_NOW | RTLD_GLOBAL);
    if (!lib) {
        fprintf(stderr, "error: %s\n", dlerror());
        return 2;
    }
    gemm_bf16_fn mkl = (gemm_bf16_fn)dlsym(lib, "cblas_gemm_bf16bf16f32");
    const int n = 512 * 512;
    bf16 *A = aligned_alloc(64, 2 * n), *B = aligned_alloc(64, 2 * n);
    bf16 *Ap = aligned_alloc(64, 2 * n), *Bp = aligned_alloc(64, 2 * n);
    float *C = aligned_alloc(64, 4 * n);
    for (int i = 0; i < n; i++) A[i] = to_bf16((float)(i % 7) - 3), B[i] = to_bf16((float)(i % 5) - 2);
    const int shapes[][5] = {{0, 0, 256, 256, 256}, {0, 1, 256, 256, 256}, {1, 0, 256, 256, 256},
                             {0, 0, 512, 256, 256}, {0, 1, 512, 256, 256}, {1, 0, 256, 256, 512},
                             {0, 0, 250, 256, 256}, {0, 1, 256, 6, 256}, {1, 0, 6, 256, 256}};
    printf("%-22s %8s %8s %8s %8s %9s %9s\n", "ta tb M x N x K", "pack A", "pack B", "amx", "mkl",
           "GF/s amx", "GF/s mkl");
    for (size_t s = 0; s < sizeof shapes / sizeof shapes[0]; s++) {
        const int ta = shapes[s][0], tb = shapes[s][1], M = shapes[s][2], N = shapes[s][3],
                  K = shapes[s][4], lda = ta ? M : K, ldb = tb ? K : N;
        double t[4] = {1e9, 1e9, 1e9, 1e9};
        for (int rep = 0; rep < 200; rep++) {
            double t0 = now();
            amx_pack_a(ta, M, K, A, lda, Ap);
            double t1 = now();
            amx_pack_b(tb, K, N, B, ldb, Bp);
            double t2 = now();
            amx_gemm(ta, tb, M, N, K, A, lda, B, ldb, C, N);
            double t3 = now();
            mkl(CBLAS_ROW_MAJOR, ta ? CBLAS_TRANS : CBLAS_NO_TRANS, tb ? CBLAS_TRANS : CBLAS_NO_TRANS,
                M, N, K, 1.0f, A, lda, B, ldb, 0.0f, C, N);
            double t4 = now(), d[4] = {t1 - t0, t2 - t1, t3 - t2, t4 - t3};
            for (int i = 0; i < 4; i++) t[i] = d[i] < t[i] ? d[i] : t[i];
        }
        char name[64];
        snprintf(name, sizeof name, "%d %d %dx%dx%d", ta, tb, M, N, K);
        const double fl = 2.0 * M * N * K * 1e-9;
        printf("%-22s %8.1f %8.1f %8.1f %8.1f %9.0f %9.0f\n", name, 1e6 * t[0], 1e6 * t[1],
               1e6 * t[2], 1e6 * t[3], fl / t[2], fl / t[3]);
    }
    printf("(us; pack A is skipped by amx_gemm where ta = 0 and M, K are multiples of 32)\n");
    return 0;
}

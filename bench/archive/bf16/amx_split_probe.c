/* A prototype, not used by the update: one 256^3 fp32 product as three bf16 products of
 * split operands on the kernel's AMX code (x = hi + lo, hi = bf16(x), lo = bf16(x - hi);
 * C = hi*hi + hi*lo + lo*hi, the lo*lo term dropped), against MKL's fp32 sgemm_, both
 * timed (CPU time, best of 200) and both against a float64 reference. The question: would
 * moving bf16's fp32 parts (pi(s), Q1(s, pi(s))) off sgemm_ this way pay (bench/README.md)?
 * Naive: the split, three amx_gemm() calls and two passes over C; a fused kernel (split in
 * the packing, the three products in one sweep) would do better.
 *
 *   gcc -O3 -std=gnu11 -march=native -ffp-contract=off -fno-math-errno -Iira \
 *       bench/archive/bf16/amx_split_probe.c -o /tmp/amx_split_probe -lm -ldl
 *   /tmp/amx_split_probe "$(python -c 'import torch, os; print(os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so"))')"
 */
#include "_update.c"
#include <stdio.h>
#include <time.h>
#include <dlfcn.h>
static double now(void){struct timespec t; clock_gettime(CLOCK_PROCESS_CPUTIME_ID,&t); return t.tv_sec+1e-9*t.tv_nsec;}
static void split(const float *x, bf16 *hi, bf16 *lo, int n) {
  for (int i = 0; i < n; i++) { hi[i] = to_bf16(x[i]); uint32_t u = (uint32_t)hi[i] << 16; float h; memcpy(&h, &u, 4); lo[i] = to_bf16(x[i] - h); }
}
int main(int argc, char **argv){
  if (argc < 2 || !upd_amx_available()) { fprintf(stderr, "error: needs AMX and the path of libtorch_cpu.so\n"); return 2; }
  void *h = dlopen(argv[1], RTLD_NOW|RTLD_GLOBAL);
  if (!h) { fprintf(stderr, "error: %s\n", dlerror()); return 2; }
  sgemm_fn sg = (sgemm_fn)dlsym(h, "sgemm_");
  int M=256,N=256,K=256;
  float *A=aligned_alloc(64,4*M*K), *B=aligned_alloc(64,4*K*N), *C=aligned_alloc(64,4*M*N), *C2=aligned_alloc(64,4*M*N), *T=aligned_alloc(64,4*M*N);
  bf16 *Ah=aligned_alloc(64,2*M*K), *Al=aligned_alloc(64,2*M*K), *Bh=aligned_alloc(64,2*K*N), *Bl=aligned_alloc(64,2*K*N);
  srand(1); for(int i=0;i<M*K;i++)A[i]=(float)rand()/RAND_MAX-0.5f; for(int i=0;i<K*N;i++)B[i]=(float)rand()/RAND_MAX-0.5f;
  double bs=1e9, bx=1e9;
  for (int rep=0; rep<200; rep++) {
    const float one=1, zero=0;
    double t0=now(); sg("N","N",&N,&M,&K,&one,B,&N,A,&K,&zero,C,&N); double t1=now();
    split(A,Ah,Al,M*K); split(B,Bh,Bl,K*N);
    amx_gemm(0,0,M,N,K,Ah,K,Bh,N,C2,N); amx_gemm(0,0,M,N,K,Ah,K,Bl,N,T,N);
    for(int i=0;i<M*N;i++) C2[i]+=T[i];
    amx_gemm(0,0,M,N,K,Al,K,Bh,N,T,N);
    for(int i=0;i<M*N;i++) C2[i]+=T[i];
    double t2=now();
    if(t1-t0<bs)bs=t1-t0; if(t2-t1<bx)bx=t2-t1;
  }
  double e32=0,ex=0,ref=0;
  for(int i=0;i<M;i++)for(int j=0;j<N;j++){ double d=0; for(int k=0;k<K;k++) d+=(double)A[i*K+k]*B[k*N+j];
    e32=fmax(e32,fabs(C[i*N+j]-d)); ex=fmax(ex,fabs(C2[i*N+j]-d)); ref=fmax(ref,fabs(d)); }
  printf("256^3: fp32 sgemm_ %.1f us, split bf16 x3 on AMX (naive: split + 3 calls + 2 adds) %.1f us; max error fp32 %.2e, split %.2e (max |C| %.2f)\n", bs*1e6, bx*1e6, e32, ex, ref);
}

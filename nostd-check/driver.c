/* Links the no_std staticlib like firmware would and checks that it steps. */
#include <stdio.h>

int cedm_nostd_check(unsigned steps, float *out, unsigned cap);

int main(void) {
    float a[16];
    int n = cedm_nostd_check(300, a, 16);
    if (n <= 0) {
        fprintf(stderr, "no_std check failed with code %d (-1 load, -2 step, -3 a step allocated)\n", n);
        return 1;
    }
    printf("no_std policy: 300 steps, last action");
    for (int i = 0; i < n; i++) printf(" %+.5f", a[i]);
    printf("\n");
    return 0;
}

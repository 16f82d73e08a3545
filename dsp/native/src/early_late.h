/* The update step of the early/late timing and BLF refit shared by frame_timing.h
 * (_Frames.refine_timing, batched decoder) and reply_frame.h (_Frame.refine_timing,
 * decode_reply). Static function only; build with -ffp-contract=off.
 */
#ifndef EARLY_LATE_H
#define EARLY_LATE_H

#include <math.h>

/* One pass's update from C[i][h] (re, im): the correlation of half h (0 front, 1 back; its
 * mean-removed edge weights) with the primitive at the edges offset by (i - 1) delta input
 * samples. Each half's timing offset is the parabolic peak of Re(C conj(C[1]) / |C[1]|) over
 * the three offsets (the smaller side as the floor), clipped to +-delta; their difference
 * rescales the chip length ell (clipped to 0.9 .. 1.1 per pass) about the half centres r_f,
 * r_b (chips from the frame centre). Updates centre and ell (input samples) and halves delta. */
static void early_late_update(const double C[3][2][2], double r_f, double r_b, double *centre, double *ell,
                              double *delta)
{
    double tau[2];
    for (int h = 0; h < 2; h++) {
        double mag = hypot(C[1][h][0], C[1][h][1]);
        if (mag < 1e-300) mag = 1e-300;
        double rr = C[1][h][0] / mag, ri = C[1][h][1] / mag;
        double cm[3];
        for (int i = 0; i < 3; i++)
            cm[i] = C[i][h][0] * rr - C[i][h][1] * (-ri);
        double cmin = cm[0] < cm[2] ? cm[0] : cm[2];
        if (isnan(cm[0]) || isnan(cm[2])) cmin = NAN;
        double den = 2.0 * (cm[1] - cmin);
        double t = den > 0 ? *delta * (cm[2] - cm[0]) / den : 0.0;
        if (t < -*delta) t = -*delta;
        if (t > *delta) t = *delta;
        tau[h] = t;
    }
    double sc = 1.0 + (tau[1] - tau[0]) / (*ell * (r_b - r_f));
    if (sc < 0.9) sc = 0.9;
    if (sc > 1.1) sc = 1.1;
    *centre = *centre + tau[0] - (sc - 1.0) * *ell * r_f;
    *ell = *ell * sc;
    *delta = *delta / 2.0;
}

#endif

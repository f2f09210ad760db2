/* The fields of MuJoCo 2.2.2's mjModel and mjData that the mujoco22 backend reads and writes
 * (sim/src/physics/mj22.rs), compiled against Debian's 2.2.2 headers (/usr/include/mujoco) by
 * sim/build.rs, so that their layout is the headers' own and never written out by hand.
 *
 * These functions touch struct fields only: none calls a MuJoCo function, so the binary keeps no
 * reference to a 2.2.2 symbol (both libraries export the same names; 2.2.2 is opened at run time).
 * Every name starts with cedm22_. */
#include <stddef.h>
#include <mujoco/mujoco.h>

#if mjVERSION_HEADER != 222
#error "sim/src/physics/mj22_fields.c needs MuJoCo 2.2.2's headers (mjVERSION_HEADER 222)"
#endif

int cedm22_header_version(void) { return mjVERSION_HEADER; }
size_t cedm22_sizeof_vfs(void) { return sizeof(mjVFS); }
size_t cedm22_sizeof_model(void) { return sizeof(mjModel); }
size_t cedm22_sizeof_data(void) { return sizeof(mjData); }

void* cedm22_vfs_filedata(mjVFS* vfs, int i) { return vfs->filedata[i]; }
int cedm22_vfs_filesize(const mjVFS* vfs, int i) { return vfs->filesize[i]; }

int cedm22_nq(const mjModel* m) { return m->nq; }
int cedm22_nv(const mjModel* m) { return m->nv; }
int cedm22_nu(const mjModel* m) { return m->nu; }
int cedm22_nbody(const mjModel* m) { return m->nbody; }
double cedm22_timestep(const mjModel* m) { return m->opt.timestep; }
double* cedm22_body_mass(mjModel* m) { return m->body_mass; }
double* cedm22_dof_M0(mjModel* m) { return m->dof_M0; }
double* cedm22_qpos0(mjModel* m) { return m->qpos0; }
void cedm22_set_stat(mjModel* m, double meanmass, double meaninertia) {
  m->stat.meanmass = meanmass;
  m->stat.meaninertia = meaninertia;
}
double cedm22_stat_meanmass(const mjModel* m) { return m->stat.meanmass; }
double cedm22_stat_meaninertia(const mjModel* m) { return m->stat.meaninertia; }

double* cedm22_qpos(mjData* d) { return d->qpos; }
double* cedm22_qvel(mjData* d) { return d->qvel; }
double* cedm22_ctrl(mjData* d) { return d->ctrl; }
// the counts of the 7 kinds cedm names (sim/src/warnings.rs, 3.17's mjtWarning order), by name:
// 2.2.2 has one more, mjWARN_VGEOMFULL (visual geoms, never raised by mj_step), before BADQPOS
void cedm22_warning_counts(const mjData* d, long long out[7]) {
  const int kinds[7] = {mjWARN_INERTIA, mjWARN_CONTACTFULL, mjWARN_CNSTRFULL, mjWARN_BADQPOS,
                        mjWARN_BADQVEL, mjWARN_BADQACC,     mjWARN_BADCTRL};
  for (int i = 0; i < 7; i++) {
    int n = d->warning[kinds[i]].number;
    out[i] = n > 0 ? n : 0;
  }
}

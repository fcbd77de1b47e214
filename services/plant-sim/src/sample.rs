//! What the plant publishes of its state: JointState, BodyState and SimTruth (crate docs,
//! Outputs), and the mechanical energy.

use husky_model::LEGS;
use husky_model::kinematics::leg_offset_jacobian;
use ipc_types::{
    BodyState, Header, JointState, Message, SimTruth, Source, body_valid, drive_status,
};

use crate::Plant;

impl Plant {
    /// The current sample (the state after the last step, or the initial state), without stepping.
    pub fn sample(&self) -> (JointState, BodyState, SimTruth) {
        let header = Header::new(
            Source::Sim,
            self.epoch,
            self.tick,
            self.tick * self.period_ns,
        );
        let b = &self.body;
        let legs = &self.legs;

        let mut js = JointState::zeroed();
        js.header = header;
        js.position = legs.joints.q;
        js.velocity = legs.joints.qd;
        for i in 0..LEGS {
            let (_, j) = leg_offset_jacobian(self.params.l1, self.params.l2, &legs.trig[i]);
            let tau = j.transpose() * b.q.inverse_transform_vector(&self.foot_force[i]);
            js.torque[3 * i..3 * i + 3].copy_from_slice(tau.as_slice());
        }
        for (jn, st) in js.status.iter_mut().enumerate() {
            *st = drive_status::ENABLED;
            if self.drives.at_limit(jn, legs.joints.q[jn]) {
                *st |= drive_status::AT_LIMIT;
            }
        }

        let qc = b.q.quaternion();
        let orientation = [qc.w, qc.i, qc.j, qc.k];
        let mut bs = BodyState::zeroed();
        bs.header = header;
        bs.orientation = orientation;
        bs.angular_velocity = b.w.into();
        bs.specific_force = self.specific_force.into();
        if let Some(imu) = &self.imu {
            let qm = imu.orientation(&b.q);
            let qm = qm.quaternion();
            bs.orientation = [qm.w, qm.i, qm.j, qm.k];
            bs.angular_velocity = (b.w + imu.gyro).into();
            bs.specific_force = (self.specific_force + imu.accel).into();
        }
        bs.position = b.p.into();
        bs.velocity = b.v.into();
        bs.valid = body_valid::ALL;

        let mut st = SimTruth::zeroed();
        st.header = header;
        st.position = b.p.into();
        st.orientation = orientation;
        st.velocity = b.v.into();
        st.angular_velocity = b.w.into();
        let mut mask = 0;
        for i in 0..LEGS {
            let (r, rd) = (legs.kin.foot(i), legs.kin.foot_rate(i));
            st.foot_position[i] = b.point_to_world(&r).into();
            st.foot_velocity[i] = b.point_velocity(&r, &rd).into();
            st.foot_force[i] = self.foot_force[i].into();
            st.slip_speed[i] = self.slip[i];
            if self.foot_force[i].z > 0.0 {
                mask |= 1 << i;
            }
        }
        st.contact_mask = mask;
        st.energy = self.energy();
        (js, bs, st)
    }

    /// Mechanical energy now: kinetic + gravitational (zero at z = 0) + ground springs (and the
    /// stick-slip step's shear springs, as at the tick's last kick), J. The drives and the
    /// thrusters do work on it; the ground damper and friction take it away.
    pub fn energy(&self) -> f64 {
        let b = &self.body;
        let mut e = self.params.kinetic_energy(b) - self.params.mass * self.gravity.dot(&b.p);
        if self.options.contact {
            for i in 0..LEGS {
                let p = b.point_to_world(&self.legs.kin.foot(i));
                if p.z < 0.0 {
                    e += 0.5 * self.params.ground.k * p.z * p.z;
                }
            }
            e += self.solver.shear_energy();
        }
        e
    }
}

use super::*;

const DT: f64 = 1.0 / PHYSICS_HZ;

fn hovering_at(z: f64) -> Quadrotor {
    let mut q = Quadrotor::new(QuadParams::default(), Vector3::new(0.0, 0.0, z), 0.0).unwrap();
    q.set_hovering();
    q
}

/// Step response metrics of one Euler axis: (overshoot fraction, settle time into a 5 % band).
fn step_metrics(samples: &[(f64, f64)], start: f64, goal: f64) -> (f64, f64) {
    let span = goal - start;
    let mut peak: f64 = 0.0;
    let mut settle = 0.0;
    for &(t, v) in samples {
        let frac = (v - start) / span;
        peak = peak.max(frac);
        if ((v - goal) / span).abs() > 0.05 {
            settle = t;
        }
    }
    (peak - 1.0, settle)
}

#[test]
fn hover_holds_altitude_for_ten_seconds() {
    let mut q = hovering_at(-10.0);
    let target = AttitudeTarget::level(0.0, VerticalCommand::ClimbRate { climb_mps: 0.0 });
    let mut worst: f64 = 0.0;
    for _ in 0..(10.0 * PHYSICS_HZ) as usize {
        q.step(DT, &target, 0.0);
        worst = worst.max((q.state.pos_ned.z + 10.0).abs());
    }
    assert!(worst < 0.03, "altitude error {worst} m");
    assert!(q.state.vel_ned.norm() < 0.01);
    let (r, p, _) = q.state.euler_rad();
    assert!(r.abs() < 1e-3 && p.abs() < 1e-3);
    let thrust_frac: f64 = q.motor_commands().iter().sum::<f64>() / 4.0;
    assert!(
        (thrust_frac - q.hover_thrust()).abs() < 0.01,
        "{thrust_frac}"
    );
}

#[test]
fn free_fall_accelerates_at_g_with_motors_off() {
    let mut p = QuadParams::default();
    p.airframe.drag_linear_nspm = 0.0;
    p.airframe.drag_quadratic_nspm2 = 0.0;
    let mut q = Quadrotor::new(p, Vector3::new(0.0, 0.0, -100.0), 0.3).unwrap();
    let off = AttitudeTarget::level(0.0, VerticalCommand::Off);
    for _ in 0..400 {
        q.step(DT, &off, 0.0);
    }
    assert!(
        (q.state.vel_ned.z - GRAVITY_MPS2).abs() < 1e-9,
        "{}",
        q.state.vel_ned.z
    );
    let fallen = q.state.pos_ned.z + 100.0;
    assert!((fallen - 0.5 * GRAVITY_MPS2).abs() < 0.02, "{fallen}");
    assert!(!q.state.landed);
    // with drag the fall is slower but starts at g
    let mut q = Quadrotor::new(QuadParams::default(), Vector3::new(0.0, 0.0, -100.0), 0.0).unwrap();
    q.step(DT, &off, 0.0);
    assert!((q.state.vel_ned.z / DT - GRAVITY_MPS2).abs() < 1e-6);
}

fn attitude_step(axis: usize, goal_rad: f64) -> (f64, f64) {
    let mut q = hovering_at(-30.0);
    let mut t = AttitudeTarget::level(0.0, VerticalCommand::ClimbRate { climb_mps: 0.0 });
    match axis {
        0 => t.roll_rad = goal_rad,
        1 => t.pitch_rad = goal_rad,
        _ => t.yaw_rad = goal_rad,
    }
    let mut samples = Vec::new();
    for i in 0..(2.0 * PHYSICS_HZ) as usize {
        q.step(DT, &t, 0.0);
        let (r, p, y) = q.state.euler_rad();
        samples.push(((i + 1) as f64 * DT, [r, p, y][axis]));
    }
    step_metrics(&samples, 0.0, goal_rad)
}

#[test]
fn roll_and_pitch_steps_settle_without_oscillation() {
    for axis in 0..2 {
        for goal in [20f64.to_radians(), -20f64.to_radians()] {
            let (overshoot, settle) = attitude_step(axis, goal);
            eprintln!(
                "axis {axis} goal {goal:.3}: overshoot {:.1} %, settle {settle:.3} s",
                overshoot * 100.0
            );
            assert!(overshoot < 0.15, "axis {axis} overshoot {overshoot}");
            assert!(settle < 0.5, "axis {axis} settle {settle}");
        }
    }
}

#[test]
fn yaw_step_settles_without_oscillation() {
    let (overshoot, settle) = attitude_step(2, 45f64.to_radians());
    eprintln!(
        "yaw 45 deg: overshoot {:.1} %, settle {settle:.3} s",
        overshoot * 100.0
    );
    assert!(overshoot < 0.15, "overshoot {overshoot}");
    assert!(settle < 1.5, "settle {settle}");
}

#[test]
fn climb_rate_is_tracked_up_and_down() {
    let mut q = hovering_at(-20.0);
    for climb in [2.5, -1.5, 0.0] {
        let t = AttitudeTarget::level(0.0, VerticalCommand::ClimbRate { climb_mps: climb });
        for _ in 0..(3.0 * PHYSICS_HZ) as usize {
            q.step(DT, &t, 0.0);
        }
        let measured = -q.state.vel_ned.z;
        assert!(
            (measured - climb).abs() < 0.08,
            "climb {climb}: measured {measured}"
        );
    }
}

#[test]
fn raw_thrust_hover_and_climb() {
    let mut q = hovering_at(-20.0);
    let h = q.hover_thrust();
    let t = AttitudeTarget::level(0.0, VerticalCommand::Thrust { thrust: h });
    for _ in 0..400 {
        q.step(DT, &t, 0.0);
    }
    assert!(q.state.vel_ned.z.abs() < 0.05, "{}", q.state.vel_ned.z);
    let t = AttitudeTarget::level(0.0, VerticalCommand::Thrust { thrust: 0.8 });
    for _ in 0..400 {
        q.step(DT, &t, 0.0);
    }
    assert!(q.state.vel_ned.z < -5.0, "{}", q.state.vel_ned.z);
}

#[test]
fn body_rate_command_rotates_at_that_rate() {
    let mut q = hovering_at(-20.0);
    let mut t = AttitudeTarget::level(0.0, VerticalCommand::ClimbRate { climb_mps: 0.0 });
    t.body_rates_rads = Some(Vector3::new(0.0, 0.0, 0.5));
    for _ in 0..800 {
        q.step(DT, &t, 0.0);
    }
    assert!(
        (q.state.rates_body_rads.z - 0.5).abs() < 0.02,
        "{}",
        q.state.rates_body_rads.z
    );
}

#[test]
fn ground_contact_supports_and_lands() {
    // resting on elevated ground with motors off
    let mut q = Quadrotor::new(QuadParams::default(), Vector3::new(3.0, 4.0, -5.0), 0.0).unwrap();
    let off = AttitudeTarget::level(0.0, VerticalCommand::Off);
    for _ in 0..800 {
        q.step(DT, &off, 5.0);
    }
    assert!((q.state.pos_ned.z + 5.0).abs() < 1e-9 && q.state.landed);
    // dropped from 2 m: never below ground, ends landed and still
    let mut q = Quadrotor::new(QuadParams::default(), Vector3::new(0.0, 0.0, -2.0), 0.0).unwrap();
    q.state.vel_ned.x = 3.0;
    for _ in 0..1600 {
        q.step(DT, &off, 0.0);
        assert!(q.state.pos_ned.z <= 1e-12);
    }
    assert!(q.state.landed);
    assert!(
        q.state.vel_ned.norm() < 1e-6,
        "friction stops it: {:?}",
        q.state.vel_ned
    );
    // ground idle stays landed; a positive climb takes off
    let idle = AttitudeTarget::level(0.0, VerticalCommand::GroundIdle);
    for _ in 0..400 {
        q.step(DT, &idle, 0.0);
    }
    assert!(q.state.landed);
    let up = AttitudeTarget::level(0.0, VerticalCommand::ClimbRate { climb_mps: 1.0 });
    for _ in 0..1200 {
        q.step(DT, &up, 0.0);
    }
    assert!(
        !q.state.landed && q.state.pos_ned.z < -1.0,
        "z {}",
        q.state.pos_ned.z
    );
}

#[test]
fn a_wreck_tips_onto_its_side_with_rates_the_gyro_sees() {
    // Dropped from 3 m with dead motors and a rest roll of 80 deg (the JSON backend's wreck).
    let mut q = Quadrotor::new(QuadParams::default(), Vector3::new(0.0, 0.0, -3.0), 0.5).unwrap();
    q.state.rest_roll_rad = 80f64.to_radians();
    let mut integrated_roll = 0.0;
    let mut max_rate: f64 = 0.0;
    for _ in 0..(3.0 / DT) as usize {
        q.step_motors(DT, &[0.0; 4], 0.0);
        integrated_roll += q.state.rates_body_rads.x * DT;
        max_rate = max_rate.max(q.state.rates_body_rads.norm());
    }
    let (roll, pitch, yaw) = q.state.euler_rad();
    assert!((roll.to_degrees() - 80.0).abs() < 1.0, "on its side: roll {:.1} deg", roll.to_degrees());
    assert!(pitch.abs() < 0.02 && (yaw - 0.5).abs() < 0.02, "pitch {pitch}, yaw {yaw}");
    // The attitude changed through the body rates, not behind the gyro's back.
    assert!((integrated_roll - roll).abs() < 0.05, "integrated rate {integrated_roll} vs roll {roll}");
    assert!(max_rate <= 3.0 + 1e-9 && q.state.rates_body_rads.norm() < 0.01, "{max_rate}");
    assert!(q.state.pos_ned.z <= 1e-12 && q.state.vel_ned.norm() < 1e-6);
}

#[test]
fn long_steps_are_subdivided_and_bad_input_is_harmless() {
    let mut a = hovering_at(-10.0);
    let mut b = hovering_at(-10.0);
    let t = AttitudeTarget::level(0.2, VerticalCommand::ClimbRate { climb_mps: 1.0 });
    for _ in 0..40 {
        a.step(10.0 * DT, &t, 0.0);
    }
    for _ in 0..400 {
        b.step(DT, &t, 0.0);
    }
    assert!((a.state.pos_ned - b.state.pos_ned).norm() < 1e-9);
    let bad = AttitudeTarget {
        roll_rad: f64::NAN,
        pitch_rad: f64::INFINITY,
        yaw_rad: f64::NAN,
        yaw_rate_rads: f64::NAN,
        body_rates_rads: None,
        vertical: VerticalCommand::ClimbRate {
            climb_mps: f64::NAN,
        },
    };
    a.step(DT, &bad, 0.0);
    a.step(f64::NAN, &t, 0.0);
    assert!(a.state.pos_ned.iter().all(|v| v.is_finite()));
    assert!(Quadrotor::new(
        QuadParams {
            airframe: AirframeParams {
                mass_kg: -1.0,
                ..Default::default()
            },
            ..Default::default()
        },
        Vector3::zeros(),
        0.0
    )
    .is_err());
}

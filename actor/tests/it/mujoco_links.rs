//! Proves that libmujoco is found and works: compile an MJCF model and step it.

use metahrl_actor::sim;

const BALL: &str = r#"
<mujoco>
  <option timestep="0.01" integrator="RK4"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="ball" pos="0 0 1">
      <freejoint/>
      <geom type="sphere" size="0.1" density="1000"/>
    </body>
  </worldbody>
</mujoco>
"#;

#[test]
fn libmujoco_3_17_compiles_and_steps_a_model() {
    assert_eq!(sim::mujoco_version(), 3_017_000, "the linked libmujoco is not 3.17.0");
    let model = sim::compile(BALL).expect("a valid model compiles");
    let mut data = model.make_data();
    assert!((data.qpos()[2] - 1.0).abs() < 1e-12);
    // Free fall for 0.3 s: z = 1 - g t^2 / 2, RK4 is exact to rounding for constant acceleration.
    for _ in 0..30 {
        data.step();
    }
    let g = 9.81;
    let expected = 1.0 - 0.5 * g * 0.3f64.powi(2);
    assert!((data.qpos()[2] - expected).abs() < 1e-9, "z = {}", data.qpos()[2]);
    // Then it lands and rests on the floor at its radius.
    for _ in 0..300 {
        data.step();
    }
    assert!((data.qpos()[2] - 0.1).abs() < 0.01, "z = {}", data.qpos()[2]);
}

#[test]
fn a_broken_model_is_an_error_not_a_crash() {
    let err = sim::compile("<mujoco><worldbody><geom type=\"nonsense\"/></worldbody></mujoco>").unwrap_err();
    assert!(err.to_string().contains("could not compile"), "{err}");
}

//! plan: the plan stage, which chooses ports and arm set-ups from the fitted anatomy and the robot models.
//!
//! * [`abdominal`]: Song et al. 2020, combined cholecystectomy and appendectomy, NSGA-II over the six passive
//!   joint angles of the two instrument arms (GDI and CI objectives, Pareto front, Schemes I-III).
pub mod abdominal;

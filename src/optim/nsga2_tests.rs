//! Tests of NSGA-II.

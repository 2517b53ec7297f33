pub mod r2r_data;

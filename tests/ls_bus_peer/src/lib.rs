#![allow(unexpected_cfgs)] // fmi-export's export macro tests a cfg of its own
//! A CAN echo node as a network FMU: each CAN frame received on its terminal goes out again at the
//! next communication point, under its identifier + ECHO_OFFSET, with the same data.

use std::borrow::Cow;

use fmi::fmi3::{Fmi3Error, Fmi3Res};
use fmi_export::{
    fmi3::{CSDoStepResult, Context, DefaultLoggingCategory, UserModel},
    FmuModel,
};
use fmi_ls_bus::can::{CanBus, LsBusCanArbitrationLostBehavior, LsBusCanOp};

const ECHO_OFFSET: u32 = 0x400;

#[derive(FmuModel, Debug, Default)]
#[model(co_simulation = true, model_exchange = false, user_model = false)]
struct LsBusEcho {
    #[child(prefix = "CanChannel")]
    #[terminal(name = "CanChannel")]
    can: CanBus,

    /// Frames received and waiting for the next communication point: (identifier, data)
    #[variable(skip)]
    waiting: Vec<(u32, Vec<u8>)>,

    /// CAN frames received
    #[variable(causality = Output, variability = Discrete, initial = Exact, start = 0)]
    frames_received: i32,

    /// CAN frames echoed
    #[variable(causality = Output, variability = Discrete, initial = Exact, start = 0)]
    frames_echoed: i32,

    #[variable(
        name = "org.fmi_standard.fmi_ls_bus.Can_BusNotifications",
        causality = StructuralParameter,
        variability = Fixed,
        initial = Exact,
        start = false
    )]
    can_bus_notifications: bool,
}

impl UserModel for LsBusEcho {
    type LoggingCategory = DefaultLoggingCategory;

    fn configurate(&mut self, _context: &dyn Context<Self>) -> Result<(), Fmi3Error> {
        self.can.reset_buffers();
        self.waiting.clear();
        self.can
            .tx_send_batch(|bus| {
                bus.write_operation(LsBusCanOp::ConfigBaudrate(1_000_000))?;
                bus.write_operation(LsBusCanOp::ConfigArbitrationLost(
                    LsBusCanArbitrationLostBehavior::BufferAndRetransmit,
                ))?;
                Ok(())
            })
            .map_err(|_| Fmi3Error::Error)?;
        Ok(())
    }

    fn calculate_values(&mut self, _context: &dyn Context<Self>) -> Result<Fmi3Res, Fmi3Error> {
        Ok(Fmi3Res::OK)
    }

    fn event_update(
        &mut self,
        _context: &dyn Context<Self>,
        event_flags: &mut fmi::EventFlags,
    ) -> Result<Fmi3Res, Fmi3Error> {
        let waiting = &mut self.waiting;
        let mut received = 0;
        self.can
            .process_rx(|op| {
                if let LsBusCanOp::Transmit { id, data, .. } = op {
                    waiting.push((id + ECHO_OFFSET, data.to_vec()));
                    received += 1;
                }
            })
            .map_err(|_| Fmi3Error::Error)?;
        self.frames_received += received;
        self.can.clear_after_event();
        event_flags.reset();
        Ok(Fmi3Res::OK)
    }

    fn do_step(
        &mut self,
        context: &mut dyn Context<Self>,
        current_communication_point: f64,
        communication_step_size: f64,
        _no_set_fmu_state_prior_to_current_point: bool,
    ) -> Result<CSDoStepResult, Fmi3Error> {
        let target_time = current_communication_point + communication_step_size;
        let waiting = std::mem::take(&mut self.waiting);
        let echoed = waiting.len() as i32;
        let event_needed = self
            .can
            .tx_send_batch(|bus| {
                for (id, data) in &waiting {
                    bus.write_operation(LsBusCanOp::Transmit { id: *id, ide: 0, rtr: 0, data: Cow::Borrowed(data) })?;
                }
                Ok(())
            })
            .map_err(|_| Fmi3Error::Error)?;
        self.frames_echoed += echoed;
        context.set_time(target_time);
        Ok(CSDoStepResult {
            event_handling_needed: event_needed,
            terminate_simulation: false,
            early_return: false,
            last_successful_time: target_time,
        })
    }
}

fmi_export::export_fmu!(LsBusEcho);

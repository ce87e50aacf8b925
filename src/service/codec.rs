//! The protobuf codec of the generated services (build.rs `codec_path`): tonic-prost's, except
//! that bytes that do not decode as the request are the client's fault, INVALID_ARGUMENT
//! naming the message path prost reports (e.g. `request: failed to decode Protobuf message:
//! PlanRequest.bev_history: BevRaster.data: buffer underflow`), instead of tonic's INTERNAL; and
//! a `PlanRequest` whose repeated fields hold more entries than the server accepts is refused
//! from its wire counts before prost builds them (`super::wire`).
use std::any::TypeId;
use std::marker::PhantomData;

use prost::Message;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic::{Code, Status};
use tonic_prost::{ProstCodec, ProstDecoder, ProstEncoder};

use crate::proto::PlanRequest;

#[derive(Debug, Clone)]
pub struct DapCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for DapCodec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

impl<T, U> Codec for DapCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = RequestDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::default().encoder()
    }

    fn decoder(&mut self) -> Self::Decoder {
        RequestDecoder(ProstCodec::<T, U>::default().decoder())
    }
}

#[derive(Debug, Clone)]
pub struct RequestDecoder<U>(ProstDecoder<U>);

impl<U: Message + Default + 'static> Decoder for RequestDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        if TypeId::of::<U>() == TypeId::of::<PlanRequest>() {
            use prost::bytes::Buf;
            // The message is one contiguous buffer; were it not, prost's own decode still runs.
            let whole = buf.chunk();
            if whole.len() == buf.remaining() {
                super::wire::check_plan_request(whole).map_err(Status::invalid_argument)?;
            }
        }
        self.0.decode(buf).map_err(|s| match s.code() {
            Code::Internal => Status::invalid_argument(format!("request: {}", s.message())),
            _ => s,
        })
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.0.buffer_settings()
    }
}
